"""What a long run keeps instead of lists that grow with it: the world's finished results on disk
(radio.journal.Spool), the recorder's sequence numbers as a floor and its gaps (radio.mcap_writer.SeqSet),
the coordinator's episodes streamed to JSON Lines with histograms of their response times
(worldsim.run.EpisodeLog)."""
from __future__ import annotations

import json

import numpy as np

from radio.journal import Spool
from radio.mcap_writer import SeqSet
from worldsim.run import RESPONSE_PARTS, EpisodeLog, read_episodes


def test_spool_reads_back_what_it_was_given():
    items = [bytes([k]) * k for k in range(50)]
    s = Spool(items[:10])
    for data in items[10:]:
        s.append(data)
    assert len(s) == 50 and list(s) == items and s[-1] == items[-1] and s[3] == items[3]


def test_seqset_keeps_only_what_lies_past_a_gap():
    s = SeqSet({1, 2, 5})
    assert (s.floor, 3 in s, 5 in s) == (2, False, True)
    for seq in np.random.default_rng(0).permutation(np.arange(3, 10_001)).tolist():
        s.add(int(seq))
    assert s.floor == 10_000 and not s._above and 10_000 in s and 10_001 not in s


def result(k: int, decisions: int) -> dict:
    resp = {name: list(range(100, 100 + decisions)) for name in RESPONSE_PARTS}
    return {"episode": k, "seed": 1000 + k, "map_hash": "h", "metrics": {"success": k % 2 == 0, "decisions": decisions},
            "wall_ms": 10.0, "actions": [1] * decisions, "response": resp | {"summary": {"n": decisions}}}


def test_episode_log_streams_lines_and_counts_each_episode_once(tmp_path):
    log = EpisodeLog(tmp_path / "run.jsonl")
    for k in (0, 1, 1, 2):  # a restarted coordinator is re-sent results it has
        log.add(result(k, 5 + k))
    log.close()
    lines = list(read_episodes(tmp_path / "run.jsonl"))
    assert [ep["episode"] for ep in lines] == [0, 1, 2] and "response" not in lines[0]
    assert (len(log), log.successes, log.decisions, 1 in log, 3 in log) == (3, 2, 18, True, False)
    assert log.parts["response_us"].n == 18 and log.parts["transport_us"].summary()["max"] == 0
    assert json.loads(json.dumps(log.parts["response_us"].to_dict()))["n"] == 18
