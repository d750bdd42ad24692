"""Writes docs/live_layout.json, the Foxglove layout of the live view and of recordings (docs/live.md),
with foxglove-sdk's layout types, so the panels name the topics `radio.foxglove_channels` serves.

    .venv/bin/python scripts/make_live_layout.py
"""
from __future__ import annotations

import sys
from pathlib import Path

import foxglove.layouts as fl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from radio.foxglove_channels import FRAME, TOPICS  # noqa: E402

OUT = ROOT / "docs" / "live_layout.json"


def layout() -> fl.Layout:
    assert {"/map", "/scene", "/decision", "/values", "/response", "/events"} == set(TOPICS)
    scene = fl.ThreeDeePanel(title="map, rovers, trails, vision windows", config=fl.ThreeDeeConfig(
        fixed_frame=FRAME, follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(distance=30.0, perspective=False, phi=0.0, target=(10.0, 10.0, 0.0)),
        topics={"/map": fl.BaseRendererGridTopicSettings(visible=True, color_mode="gradient", color_field="terrain",
                                                          gradient=("#d9d4c7", "#3b3b3b"), min_value=0, max_value=2),
                "/scene": fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    plot = fl.PlotPanel(title="response time and its parts (us)", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"/response.{part}") for part in ("response_us", "transport_us", "policy_us", "rover_us")],
        show_legend=True))
    decision = fl.RawMessagesPanel(title="the decision", config=fl.RawMessagesConfig(topic_path="/decision"))
    values = fl.RawMessagesPanel(title="the policy's value per action (Q or logits)",
                                 config=fl.RawMessagesConfig(topic_path="/values"))
    log = fl.LogPanel(title="episodes, decisions, link events", config=fl.LogConfig(topic_to_render="/events"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=decision), fl.SplitItem(proportion=1, content=values),
        fl.SplitItem(proportion=1, content=plot),
        fl.SplitItem(proportion=1, content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=scene), fl.SplitItem(proportion=2, content=right)]))


if __name__ == "__main__":
    OUT.write_text(layout().to_json() + "\n")
    print(f"wrote {OUT}")
