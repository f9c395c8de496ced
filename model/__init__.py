"""InterDiff: forecasting 3D human-object interactions with physics-informed diffusion.

This package holds the data, geometry, networks, diffusion and evaluation code. It imports
no web, gRPC or Redis code; the service in ``service/`` depends on it, never the other way.
"""
