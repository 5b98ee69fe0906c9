"""The Foxglove layout of a run (``docs/foxglove-layout.json``), built with foxglove-sdk's layout types.

It opens the channels of ``view.foxglove`` (a run.mcap or ``chatterfree run --foxglove``):
a top-down 3D scene that follows the formation frame, the formation error on a log10 scale,
v and omega of every robot, the links' states, and the event log. The plots expand each
per-robot array by index, so one layout fits any number of robots.

``python -m chatterfree.drawing.layout [OUT.json]`` writes it (default: stdout).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl

from .foxglove import FORMATION_FRAME, WORLD_FRAME

__all__ = ["layout", "layout_json", "series_paths", "TOPICS_3D"]

TOPICS_3D = ("/scene", "/trails", "/robots")


def _plot(title: str, paths: list[tuple[str, str, bool]], y_label: str, legend: bool = True) -> fl.PlotPanel:
    """A time plot of (path, label, per-robot array: one series per index) series."""
    series = [fl.PlotSeries(value=v, label=label, enabled=True, timestamp_method="receiveTime",
                            array_expansion="byIndex" if per_index else None) for v, label, per_index in paths]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=legend, legend_display="floating",
                                                           floating_legend_position="top-right", x_axis_val="timestamp",
                                                           y_axis_label=y_label, is_synced=True))


def layout() -> fl.Layout:
    scene = fl.ThreeDeePanel(title="formation (top-down, follows the formation frame)", config=fl.ThreeDeeConfig(
        follow_tf=FORMATION_FRAME, follow_mode="follow-position", fixed_frame=WORLD_FRAME,
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=22.0, phi=0.0, theta_offset=0.0),
        scene=fl.BaseRendererSceneSettings(background_color="#121216",
                                           transforms=fl.BaseRendererTransforms(visible=False, show_label=False)),
        topics={t: fl.BaseRendererSceneUpdateTopicSettings(visible=True) if t != "/robots"
                else fl.BaseRendererPointCloudTopicSettings(visible=True, point_size=4.0, color_mode="rgba-fields")
                for t in TOPICS_3D},
        layers={"grid": fl.BaseRendererGridLayerSettings(frame_id=WORLD_FRAME, size=200.0, divisions=100.0, color="#3a3a44",
                                                         line_width=1.0)},
    ))
    error = _plot("formation error [log10 m]", [("/metrics/formation_error.log10_max", "max", False),
                                                ("/metrics/formation_error.log10_per_robot", "robot", True)], "log10 error [m]")
    v = _plot("v [m/s]", [("/metrics/controls.v", "robot", True)], "v [m/s]", legend=False)
    omega = _plot("ω [rad/s]", [("/metrics/controls.omega", "robot", True)], "ω [rad/s]", legend=False)
    links = _plot("links up (1) / down (0)", [("/metrics/links.edges_up", "edge", True), ("/metrics/links.pins_up", "pin", True)],
                  "up")
    log = fl.LogPanel(config=fl.LogConfig(topic_to_render="/events"))
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=error), fl.SplitItem(proportion=2, content=v), fl.SplitItem(proportion=2, content=omega),
        fl.SplitItem(proportion=2, content=links), fl.SplitItem(proportion=2, content=log)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[fl.SplitItem(proportion=3, content=scene),
                                                                       fl.SplitItem(proportion=2, content=right)]))


def layout_json() -> str:
    """The layout as pretty JSON (what docs/foxglove-layout.json holds)."""
    return json.dumps(json.loads(layout().to_json()), indent=2, ensure_ascii=False) + "\n"


def series_paths(doc: dict[str, object]) -> list[str]:
    """Every plot series path (``/topic.field``) in a layout document."""
    out: list[str] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            if node.get("panelType") == "Plot":
                cfg = node.get("config")
                if isinstance(cfg, dict):
                    out.extend(str(p["value"]) for p in cfg.get("paths", []) if isinstance(p, dict) and "value" in p)
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(doc)
    return out


if __name__ == "__main__":
    text = layout_json()
    if len(sys.argv) > 1:
        Path(sys.argv[1]).write_text(text)
    else:
        sys.stdout.write(text)
