"""The Foxglove layout for a recording or the live view (docs/foxglove-layout.json), built with the Foxglove SDK's
layout types: the camera image with its annotations, the 3D scene (display frame `map`, z up), the mode over time,
the setpoint and the tracking error, and the event log.

    python -m companion.recording.layout docs/foxglove-layout.json
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl

from .recorder import (
    TOPIC_ANNOTATIONS,
    TOPIC_CALIBRATION,
    TOPIC_EVENTS,
    TOPIC_FENCE,
    TOPIC_IMAGE,
    TOPIC_SCENE,
    TOPIC_TF,
    TOPIC_TICK,
)
from .scene import FRAME_BODY, FRAME_MAP

__all__ = ["layout", "layout_json", "main"]


def layout() -> fl.Layout:
    image = fl.ImagePanel(
        title="camera: marker, ROI, predicted target",
        config=fl.ImageConfig(
            image_mode=fl.ImageModeConfig(
                image_topic=TOPIC_IMAGE,
                calibration_topic=TOPIC_CALIBRATION,
                annotations={TOPIC_ANNOTATIONS: fl.ImageAnnotationSettings(visible=True)},
                synchronize=False,
            ),
        ),
    )
    scene = fl.ThreeDeePanel(
        title="3D: pursuer, target estimate (2-sigma), setpoint, reach box, recovery pose, geofence",
        config=fl.ThreeDeeConfig(
            fixed_frame=FRAME_MAP,
            follow_tf=FRAME_BODY,
            camera_state=fl.ThreeDeeCameraState(distance=9.0, perspective=True, phi=55.0, target=(0.0, 0.0, 0.0)),
            topics={
                TOPIC_SCENE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                TOPIC_FENCE: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                TOPIC_TF: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
        ),
    )
    modes = fl.StateTransitionsPanel(
        title="tracker mode",
        config=fl.StateTransitionsConfig(paths=[fl.StateTransitionsSeries(value=f"{TOPIC_TICK}.mode", label="mode")]),
    )
    setpoint = fl.PlotPanel(
        title="velocity setpoint (m/s, NED)",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{TOPIC_TICK}.v_cmd_ned_m_s[{i}]", label=f"v_sp {axis}")
                for i, axis in enumerate("NED")
            ],
            show_legend=True,
        ),
    )
    metrics = fl.PlotPanel(
        title="metrics so far: AE (m), FTV",
        config=fl.PlotConfig(
            paths=[
                fl.PlotSeries(value=f"{TOPIC_TICK}.metrics.ae_m", label="AE (m)"),
                fl.PlotSeries(value=f"{TOPIC_TICK}.metrics.ftv", label="FTV"),
            ],
            show_legend=True,
        ),
    )
    events = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=TOPIC_EVENTS))
    return fl.Layout(
        content=fl.SplitContainer(
            direction="column",
            items=[
                fl.SplitItem(
                    proportion=3,
                    content=fl.SplitContainer(
                        direction="row",
                        items=[fl.SplitItem(content=image), fl.SplitItem(content=scene)],
                    ),
                ),
                fl.SplitItem(
                    proportion=2,
                    content=fl.SplitContainer(
                        direction="row",
                        items=[
                            fl.SplitItem(
                                content=fl.SplitContainer(
                                    direction="column",
                                    items=[fl.SplitItem(content=modes), fl.SplitItem(content=setpoint)],
                                )
                            ),
                            fl.SplitItem(content=metrics),
                            fl.SplitItem(content=events),
                        ],
                    ),
                ),
            ],
        )
    )


def layout_json() -> str:
    """The layout as indented JSON (what docs/foxglove-layout.json holds)."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m companion.recording.layout OUT.json", file=sys.stderr)
        return 2
    Path(args[0]).write_text(layout_json(), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
