"""A recording in Foxglove's own schemas, for the Foxglove app (`lunarfleet replay FILE --foxglove OUT.mcap`).

The fleet's recording keeps the wire bytes (msgpack), which Foxglove shows as raw
messages; this export adds what it can draw: `/map` (foxglove.Grid: terrain 0/1/2, one
per episode), `/scene` (foxglove.SceneUpdate: rovers, mines, blender, after every
decision) and `/events` (foxglove.Log: one line per decision). Frame `map`: x = column,
y = row, one unit per cell. Needs the `foxglove-sdk` package.
"""
from __future__ import annotations

from pathlib import Path

from radio.recorder import Recording
from worldsim.engine import Action, Event

COLORS = [(0.12, 0.47, 0.71), (0.84, 0.15, 0.16), (0.17, 0.63, 0.17), (0.58, 0.40, 0.74), (1.0, 0.5, 0.05),
          (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5)]


def export(rec: Recording, out: Path) -> int:
    """Write the Foxglove view of rec to out; returns the number of messages written."""
    import foxglove
    from foxglove import channels as ch
    from foxglove import messages as fm

    def stamp(ns: int) -> fm.Timestamp:
        return fm.Timestamp(ns // 10**9, ns % 10**9)

    def cube(x: float, y: float, z: float, size: float, rgb: tuple[float, float, float], a: float = 1.0):
        return fm.CubePrimitive(pose=fm.Pose(position=fm.Vector3(x=x, y=y, z=z),
                                             orientation=fm.Quaternion(x=0, y=0, z=0, w=1)),
                                size=fm.Vector3(x=size, y=size, z=size), color=fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a))

    out.parent.mkdir(parents=True, exist_ok=True)
    n = 0
    with foxglove.open_mcap(str(out), allow_overwrite=True):
        grid_ch, scene_ch, log_ch = ch.GridChannel("/map"), ch.SceneUpdateChannel("/scene"), ch.LogChannel("/events")
        maps = {m.body["episode"]: (m.body, r.log_time) for r, m in rec.by_kind("map")}
        for episode, (b, t) in sorted(maps.items()):
            grid_ch.log(fm.Grid(timestamp=stamp(t), frame_id="map", column_count=b["width"],
                                cell_size=fm.Vector2(x=1.0, y=1.0), row_stride=b["width"], cell_stride=1,
                                fields=[fm.PackedElementField(name="terrain", offset=0,
                                                              type=fm.PackedElementFieldNumericType.Uint8)],
                                data=b["grid"]), log_time=t)
            n += 1
        for r, m in rec.by_kind("event"):
            e = m.body
            mp = maps.get(e["episode"], (None, 0))[0]
            cubes = [cube(c + 0.5, row + 0.5, 0.3, 0.6, COLORS[i % len(COLORS)])
                     for i, (row, c) in enumerate(e["positions"])]
            if mp is not None:
                cubes += [cube(c + 0.5, row + 0.5, 0.05, 0.8, COLORS[i % len(COLORS)], 0.4)
                          for i, (row, c) in enumerate(mp["mines"])]
                cubes.append(cube(mp["blender"][1] + 0.5, mp["blender"][0] + 0.5, 0.1, 0.9, (1.0, 0.84, 0.0)))
            scene_ch.log(fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=stamp(r.log_time), frame_id="map",
                                                                 id="fleet", cubes=cubes)]), log_time=r.log_time)
            log_ch.log(fm.Log(timestamp=stamp(r.log_time), level=fm.LogLevel.Info, name="world",
                              message=f"episode {e['episode']} decision {m.did}: rover {e['rover']} "
                                      f"{Action(e['action']).name.lower()} -> {Event(e['event']).name.lower()}, "
                                      f"reward {e['reward']:.2f}, response {e['response_us']} us"),
                       log_time=r.log_time)
            n += 2
    return n
