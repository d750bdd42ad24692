"""Draws one frame of the live view to PNG from a recording's Foxglove channels (/map, /scene), the
messages the live viewer serves: the grid as the 3D panel's top view, and each scene entity's cubes,
lines and texts as they are, so the picture in docs/live.md shows what those messages hold.

    .venv/bin/python scripts/draw_live_frame.py out/live.mcap docs/live_frame.png --episode 0 --t 30

Needs matplotlib and protobuf (the test extra) to decode the messages with the schemas the file carries.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mcap.reader  # noqa: E402
import numpy as np  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402

TERRAIN = ["#e8e3d6", "#a89f8a", "#3b3b3b"]  # free, small obstacle, large obstacle


def messages(path: Path, topics: set[str]) -> dict[str, list]:
    """The decoded protobuf messages of `topics`, in file order."""
    out: dict[str, list] = {t: [] for t in topics}
    with open(path, "rb") as f:
        reader = mcap.reader.make_reader(f)
        classes = {}
        for schema, channel, m in reader.iter_messages(topics=sorted(topics)):
            if channel.id not in classes:
                pool = descriptor_pool.DescriptorPool()
                for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                classes[channel.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
            out[channel.topic].append(classes[channel.id].FromString(m.data))
    return out


def rgba(c) -> tuple[float, float, float, float]:
    return (c.r, c.g, c.b, c.a)


def draw(grid, scene, out: Path, title: str) -> None:
    h = len(grid.data) // grid.row_stride
    terrain = np.frombuffer(grid.data, dtype=np.uint8).reshape(h, grid.column_count)
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=110)
    ax.imshow(terrain, cmap=matplotlib.colors.ListedColormap(TERRAIN), vmin=0, vmax=2, origin="lower",
              extent=(0, grid.column_count, 0, h))
    for e in sorted(scene.entities, key=lambda e: e.id != "site"):  # the site under the rovers
        for c in e.cubes:
            p, s = c.pose.position, c.size.x
            ax.add_patch(plt.Rectangle((p.x - s / 2, p.y - s / 2), s, s, color=rgba(c.color), zorder=2))
        for ln in e.lines:
            xs, ys = [q.x for q in ln.points], [q.y for q in ln.points]
            if ln.type == 1:  # LINE_LOOP
                xs, ys = xs + xs[:1], ys + ys[:1]
            ax.plot(xs, ys, color=rgba(ln.color), lw=2 if ln.type == 0 else 1.2, zorder=3)
        for t in e.texts:
            ax.text(t.pose.position.x, t.pose.position.y, t.text, color="white", ha="center", va="center",
                    fontsize=8, weight="bold", zorder=4)
    ax.set_xlim(0, grid.column_count)
    ax.set_ylim(0, h)
    ax.set_xlabel("x = column")
    ax.set_ylabel("y = row")
    ax.set_title(title, fontsize=9)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("recording", type=Path, help="an MCAP file made with --record (or replay --foxglove)")
    p.add_argument("out", type=Path, help="the PNG to write")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--t", type=int, help="decisions applied in the episode (default: its last scene)")
    args = p.parse_args()
    got = messages(args.recording, {"/map", "/scene"})

    def meta(s) -> dict[str, int]:
        return {kv.key: int(kv.value) for kv in s.entities[0].metadata}

    scenes = [s for s in got["/scene"] if meta(s)["episode"] == args.episode]
    if not scenes:
        raise SystemExit(f"no scene of episode {args.episode} in {args.recording}")
    scene = scenes[-1] if args.t is None else next(s for s in scenes if meta(s)["t"] == args.t)
    grid = got["/map"][sorted({meta(s)["episode"] for s in got["/scene"]}).index(args.episode)]
    draw(grid, scene, args.out, f"{args.recording.name}: episode {args.episode} after {meta(scene)['t']} decisions "
                                f"(/map + /scene)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
