"""What a long run keeps instead of lists that grow with it: the world's finished results on disk
(radio.journal.Spool), the recorder's sequence numbers as a floor and its gaps (radio.mcap_writer.SeqSet),
the coordinator's episodes streamed to JSON Lines with histograms of their response times
(worldsim.run.EpisodeLog), a long run's summary without its episodes (lunarfleet.launcher.write_json),
and the recording's index without per-chunk message indexes (radio.mcap_writer.McapSink)."""
from __future__ import annotations

import json
import threading

import mcap.reader
import numpy as np

from lunarfleet.launcher import INLINE_EPISODES, write_json
from radio import wire
from radio.journal import Spool
from radio.mcap_writer import McapSink, SeqSet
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


def test_a_long_runs_summary_lists_no_episodes_and_stays_its_size(tmp_path):
    def summary_of(n: int) -> tuple[dict, int]:
        streamed, out = tmp_path / f"s{n}.jsonl", tmp_path / f"out{n}" / "run.json"
        streamed.write_text("".join(json.dumps({"episode": k, "actions": [1] * 60}) + "\n" for k in range(n)))
        write_json({"episodes_done": n, "decisions": 60 * n}, streamed, out)
        assert len(list(read_episodes(out.with_suffix(".jsonl")))) == n  # every episode in FILE.jsonl
        return json.loads(out.read_text()), out.stat().st_size

    short, _ = summary_of(INLINE_EPISODES)
    assert [ep["episode"] for ep in short["episodes"]] == list(range(INLINE_EPISODES))
    (long, size), (_, longer_size) = summary_of(INLINE_EPISODES + 1), summary_of(10 * INLINE_EPISODES)
    assert "episodes" not in long and long["episodes_file"].endswith(".jsonl") and longer_size - size < 8  # digits only


def test_the_recording_indexes_its_chunks_without_message_indexes(tmp_path):
    """The writer keeps every chunk's index entry until the file closes; without the per-channel message
    index offsets in it, ~0.3 KB per flush instead of ~1.5 KB (benchmarks/bench_memory.py)."""
    keys, flushed = wire.Keys("lunar/t"), threading.Semaphore(0)
    sink = McapSink(tmp_path / "r.mcap", keys, {}, 1024, 0.001, on_flushed=lambda seqs: flushed.release())
    data = wire.encode("control", wire.NO_DECISION, {"op": "exit", "episode": 0, "seed": 0, "nonce": 0}, "coordinator")
    for k in range(1, 4):
        sink.write(keys.event, data, k, world_seq=k)
        assert flushed.acquire(timeout=10)
    sink.close()
    with open(tmp_path / "r.mcap", "rb") as f:
        s = mcap.reader.make_reader(f).get_summary()
    assert len(s.chunk_indexes) == 3 and all(not c.message_index_offsets for c in s.chunk_indexes)
