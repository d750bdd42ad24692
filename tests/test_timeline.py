"""Where a decision's time goes (radio/timeline.py, benchmarks/timeline.py): a real fleet in each mode marks
its decision path on the host's one clock, and the marks of its processes join into each decision's phases,
none negative and together its whole span."""
from __future__ import annotations

import pytest

from benchmarks.timeline import PHASES, read_marks, split
from radio.timeline import ENV
from tests.fleet_helpers import run_cli

@pytest.mark.parametrize("mode", ["centralized", "decentralized"])
def test_every_decision_splits_into_its_hops_and_phases(tmp_path, mode, monkeypatch):
    monkeypatch.setenv(ENV, str(tmp_path / "marks"))
    r = run_cli("launch", "--policy", "belief-greedy", "--mode", mode, "--episodes", "2", "--json",
                str(tmp_path / "s.json"))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    files = sorted(p.name.rsplit("-", 1)[0] for p in (tmp_path / "marks").glob("*.tsv"))
    assert files == ["coordinator", "rover-0", "rover-1", "world"]
    rows = split(read_marks(tmp_path / "marks"), mode)
    whole = rows.pop("whole decision")
    assert set(rows) == {name for name, _, _ in PHASES[mode]}
    assert len(whole) > 50  # most decisions (not the episodes' first and last)
    for k, span in enumerate(whole):
        phases = [rows[name][k] for name in rows]
        assert min(phases) >= 0, (k, phases)  # one clock: no hop ends before it began
        assert abs(sum(phases) - span) < 1e-6 * max(span, 1) + 0.01, (k, phases, span)
