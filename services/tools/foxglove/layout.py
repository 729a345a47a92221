"""A Foxglove layout for the export and the live view, built with the SDK's layout types.

A 3-D panel on ``/scene`` looking straight down on the arena (2-D mode, world frame), beside two
Log panels: ``/inference`` (what the observer infers and the learner chooses) and ``/log`` (the
services' lines). Import it in Foxglove (Layouts -> Import from file) after opening the file or
the connection.
"""

from __future__ import annotations

import foxglove.layouts as fl

from protocols import task

from .scene import WORLD_FRAME
from .sdk import INFERENCE_TOPIC, LOG_TOPIC, SCENE_TOPIC


def layout() -> fl.Layout:
    (x0, x1), (y0, y1) = task.WALL_X, task.WALL_Y
    top_view = fl.ThreeDeePanel(
        title="top view",
        config=fl.ThreeDeeConfig(
            follow_tf=WORLD_FRAME,
            fixed_frame=WORLD_FRAME,
            follow_mode="follow-none",
            camera_state=fl.ThreeDeeCameraState(
                perspective=False,
                distance=1.6 * max(x1 - x0, y1 - y0),
                target=((x0 + x1) / 2, (y0 + y1) / 2, 0.0),
            ),
            topics={SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
        ),
    )
    logs = fl.SplitContainer(
        direction="column",
        items=[
            fl.SplitItem(content=fl.LogPanel(title="inference", config=fl.LogConfig(topic_to_render=INFERENCE_TOPIC))),
            fl.SplitItem(content=fl.LogPanel(title="services", config=fl.LogConfig(topic_to_render=LOG_TOPIC))),
        ],
    )
    return fl.Layout(
        content=fl.SplitContainer(
            direction="row", items=[fl.SplitItem(proportion=2, content=top_view), fl.SplitItem(content=logs)]
        )
    )
