"""How tests/data/camera_run.msgpack-list was made: from the recording of a real run with the
camera (default options; PNG frames of 240 x 180),

    apprentice run --phase expert --trials 1 --n-debris 2 --observer-source camera --out /tmp/camrun
    .venv/bin/python tests/data/make_camera_run.py /tmp/camrun/recording.mcap

it keeps the expert episode's camera frames of every 6th tick, the expert's RobotState of the same
ticks (the truth the test compares perception with) and every World of the episode, as recorded
(payloads untouched). The file is one msgpack array of ``[key, payload]`` pairs in recording order.
"""

from __future__ import annotations

import sys
from pathlib import Path

import msgpack
from mcap.reader import make_reader

from protocols import codec
from protocols import messages as m

EVERY = 6


def main(path: str) -> None:
    rows: list[tuple[str, bytes, object]] = []
    with open(path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages():
            try:
                _, x = codec.decode(msg.data, None, key=ch.topic)
            except Exception:
                continue
            rows.append((ch.topic, msg.data, x))
    episode = max(x.episode for _, _, x in rows if isinstance(x, m.CameraFrame))
    keep = []
    for key, data, x in rows:
        if isinstance(x, m.CameraFrame | m.RobotState) and x.episode == episode and x.tick % EVERY == 0:
            if isinstance(x, m.CameraFrame) or x.name == "expert":
                keep.append([key, data])
        elif isinstance(x, m.World) and x.episode == episode:
            keep.append([key, data])
    out = Path(__file__).with_name("camera_run.msgpack-list")
    out.write_bytes(msgpack.packb(keep))
    print(f"{out}: {len(keep)} payloads, {out.stat().st_size} bytes")


if __name__ == "__main__":
    main(sys.argv[1])
