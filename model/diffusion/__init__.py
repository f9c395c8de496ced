"""DDPM noise schedules (plain, immutable data) and the sampler (a pure function)."""
