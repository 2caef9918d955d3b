"""Draw a recording's derived Foxglove channels with matplotlib (for the README picture).

    python docs/render_view.py RECORDING.mcap OUT.png [FRACTION]

Not a Foxglove screenshot: it decodes the recording's latest /aid/scene
(foxglove.SceneUpdate) and /aid/gp/* (foxglove.Grid) messages at FRACTION (default 1: the
end) of the time from the first to the last score with the schemas stored in the file, and the
/aid/score JSON messages, and draws them roughly as the layout docs/foxglove_layout.json
arranges Foxglove's panels. Needs `protobuf` (pip install protobuf), which aid itself
does not.
"""

from __future__ import annotations

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from mcap.reader import make_reader  # noqa: E402


def message_class(schema):
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))


def messages_at(path, fraction: float):
    derived, scores = [], []
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages(log_time_order=True):
            if channel.topic == "/aid/score":
                scores.append((msg.log_time, json.loads(msg.data)))
            elif channel.topic.startswith("/aid/"):
                derived.append((msg.log_time, channel.topic, schema, msg.data))
    t0, t1 = scores[0][0], scores[-1][0]
    at = t0 + fraction * (t1 - t0) if fraction < 1 else float("inf")
    latest = {topic: message_class(schema).FromString(data)
              for t, topic, schema, data in derived if t <= at}
    return latest, [s for t, s in scores if t <= at]


def grid_array(grid) -> np.ndarray:
    n = grid.column_count
    return np.frombuffer(grid.data, "<f4").reshape(-1, n)


def draw_scene(ax, scene) -> None:
    for e in scene.entities:
        for line in e.lines:
            pts = np.array([[p.x, p.y] for p in line.points]).reshape(-1, 2)
            c = (line.color.r, line.color.g, line.color.b, line.color.a)
            if line.type == 1:  # LineLoop
                pts = np.vstack([pts, pts[:1]])
            if line.type == 2:  # LineList: pairs
                for a, b in pts.reshape(-1, 2, 2):
                    ax.plot([a[0], b[0]], [a[1], b[1]], color=c, lw=1)
            else:
                ax.plot(pts[:, 0], pts[:, 1], color=c, lw=300 * line.thickness)
        for s in e.spheres:
            ax.plot(s.pose.position.x, s.pose.position.y, "o",
                    color=(s.color.r, s.color.g, s.color.b), mec="k", ms=7)
        for t in e.texts:
            ax.text(t.pose.position.x, t.pose.position.y, t.text, fontsize=8,
                    color=(t.color.r, t.color.g, t.color.b), ha="center")


def main(path: str, out: str, fraction: float = 1.0) -> None:
    latest, scores = messages_at(path, fraction)
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.3), dpi=80, layout="constrained")
    extent = None
    for ax, (topic, cmap) in zip(axes[:3], (("/aid/gp/mean", "turbo"),
                                            ("/aid/gp/std", "turbo"),
                                            ("/aid/gp/interest", "Oranges")), strict=True):
        g = latest[topic]
        a = grid_array(g)
        x0, y0 = g.pose.position.x, g.pose.position.y
        extent = (x0, x0 + g.cell_size.x * a.shape[1], y0, y0 + g.cell_size.y * a.shape[0])
        im = ax.imshow(a, origin="lower", extent=extent, cmap=cmap, alpha=0.85)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
        draw_scene(ax, latest["/aid/scene"])
        ax.set_title(f"3D: /aid/scene + {topic}", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlim(-0.03, 1.03)
        ax.set_ylim(-0.03, 1.03)
    ax = axes[3]
    ax.plot([s["distance"] for s in scores], [s["trace"] for s in scores], "-")
    ax.set_xlabel("team distance (/aid/score.distance)")
    ax.set_ylabel("/aid/score.trace")
    ax.set_title("Plot: team covariance trace", fontsize=9)
    when = "at the end" if fraction >= 1 else f"at {fraction:.0%} of the episode"
    fig.suptitle(f"derived channels of {path.split('/')[-1]} {when}, drawn with "
                 "matplotlib from the recorded messages (not a Foxglove screenshot)",
                 fontsize=10)
    fig.savefig(out)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], float(sys.argv[3]) if len(sys.argv) > 3 else 1.0)
