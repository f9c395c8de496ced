"""The reliability suite's short version (bench/reliability.py --short --tiny) must hold:
schemathesis over the whole spec, the fuzz corpus, one Redis outage, disconnects on every
prediction route, a short soak and a SIGTERM under streams, each against a real process."""

import pytest

from bench import reliability


@pytest.mark.slow
def test_the_short_reliability_suite_holds():
    rows = reliability.run(short=True, tiny=True)
    text = reliability.table(rows, "short reliability suite")
    assert len(rows) == 6, text
    failed = [f"{r.test}: {r.measured}\n" + "\n".join(r.notes)[:3000] for r in rows if not r.ok]
    assert not failed, text + "\n".join(failed)
