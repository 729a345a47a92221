"""``apprentice export foxglove IN.mcap [IN2 ...] -o OUT.mcap``: a recording Foxglove can read.

The recorder writes msgpack, which Foxglove does not decode. The export writes, through the
foxglove-sdk's MCAP writer, every recorded key as a ``json`` channel with its JSON Schema, a top
view (``/scene``, one ``foxglove.SceneUpdate`` per tick), the robots' ``/tf``, the observer's
inferences and the learner's choices (``/inference``) and every service's log lines (``/log``,
from the run's ``logs/`` folder) - see :mod:`services.tools.foxglove.sdk`. IN may be a split set by its
recorded name; several recordings are merged by receive time; a truncated one is read up to its
last complete record. ``--png FILE`` also draws one scene (:mod:`services.tools.foxglove.render`).
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import closing
from pathlib import Path
from typing import Any

from protocols.service import EXIT_OK, UsageError
from services.nodes.recorder.reader import FileInfo, iter_merged, iter_messages, recording_files

from .scene import Scene
from .sdk import Bridge


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    f = sub.add_parser(
        "foxglove",
        help="MCAP that Foxglove decodes: JSON channels, a top view, transforms, logs",
        description=__doc__.split("\n\n")[1] if __doc__ else None,
    )
    f.add_argument(
        "inputs",
        metavar="IN",
        nargs="+",
        help="recording(s): a file, a split set by its recorded name (run.mcap for run_000.mcap, ...), or several",
    )
    f.add_argument("-o", "--out", required=True, metavar="OUT", help="the MCAP file to write (replaced if it exists)")
    f.add_argument(
        "--logs",
        metavar="DIR",
        default=None,
        help="folder of the run's service logs (*.log) for /log (default: logs/ beside the first IN, if it exists)",
    )
    f.add_argument("--no-logs", action="store_true", help="write no /log channel, even if a logs/ folder is found")
    f.add_argument("--png", metavar="FILE", default=None, help="also draw one scene of the top view to this PNG")
    f.add_argument(
        "--png-at",
        metavar="S",
        type=float,
        default=-1.0,
        help="the scene to draw: the first at or after S seconds from the recording's start (default -1: the last)",
    )
    f.add_argument(
        "--layout",
        metavar="FILE",
        default=None,
        help="also write a Foxglove layout (JSON: a top-down 3D panel on /scene, Log panels on /inference and /log)",
    )
    f.add_argument("--json", action="store_true", help="print what was written as one JSON object")


def _logs_folder(args: argparse.Namespace) -> Path | None:
    if args.no_logs:
        return None
    if args.logs is not None:
        folder = Path(args.logs)
        if not folder.is_dir():
            raise UsageError(f"--logs {args.logs}: not a folder")
        return folder
    guess = Path(args.inputs[0]).parent / "logs"
    return guess if guess.is_dir() else None


def _check(files: list[Path], out: Path, png: Path | None) -> list[tuple[str, dict[str, str]]]:
    """Refuse what cannot be written, before anything is; the first file's run metadata."""
    if out.exists() and any(f.resolve() == out.resolve() for f in files):
        raise UsageError(f"-o {out}: is one of the inputs")
    if not out.parent.is_dir():
        raise UsageError(f"-o {out}: folder {out.parent} does not exist")
    if png is not None and not png.parent.is_dir():
        raise UsageError(f"--png {png}: folder {png.parent} does not exist")
    heads = [_head(f) for f in files]  # a file that is not MCAP fails here, one line, before any is read
    return [(name, heads[0][name]) for name in ("apprentice.run", "apprentice.recording") if name in heads[0]]


def _head(path: Path) -> dict[str, dict[str, str]]:
    """The metadata records before a recording's first message (the recorder writes its own
    there); reading stops at the first message."""
    info: list[FileInfo] = []
    with closing(iter_messages(path, info)) as it:
        next(it, None)
    return info[0].metadata


class _Pick:
    """The scene ``--png`` draws: the first at or after ``at_s`` from the start, or the last."""

    def __init__(self, at_s: float) -> None:
        self.at_s, self.start_ns = at_s, -1
        self.scene: Scene | None = None

    def __call__(self, scene: Scene, log_ns: int) -> None:
        if self.at_s < 0 or (self.scene is None and log_ns - self.start_ns >= self.at_s * 1e9):
            self.scene = scene


def _stream(bridge: Bridge, files: list[Path], logs: Path | None, pick: _Pick) -> list[FileInfo]:
    """Every message of ``files`` in receive order through ``bridge``, the log lines between; returns
    what each file turned out to be (truncated or finished, once read to its end)."""
    from .logs import LogLine, read_logs

    pending: list[LogLine] = []
    infos: list[FileInfo] = []
    i = 0
    for _, msg in iter_merged(files, infos):
        if pick.start_ns < 0:
            pick.start_ns = msg.log_time
            pending = read_logs(logs, msg.log_time) if logs is not None else []
        while i < len(pending) and pending[i].stamp_ns <= msg.log_time:
            bridge.log_line(pending[i].stamp_ns, pending[i].level, pending[i].name, pending[i].text)
            i += 1
        bridge.payload(msg.key, msg.data, msg.log_time)
    for ln in pending[i:]:
        bridge.log_line(ln.stamp_ns, ln.level, ln.name, ln.text)
    return infos


def export(
    inputs: list[str],
    out: Path,
    *,
    logs: Path | None = None,
    png: Path | None = None,
    png_at_s: float = -1.0,
) -> dict[str, Any]:
    """Write ``out`` from the recordings ``inputs``; returns what was written."""
    import foxglove

    files = recording_files(inputs)
    records = _check(files, out, png)
    ctx = foxglove.Context()
    pick = _Pick(png_at_s)
    try:
        with foxglove.open_mcap(out, allow_overwrite=True, context=ctx) as writer:
            bridge = Bridge(ctx, on_scene=pick if png is not None else None)
            infos = _stream(bridge, files, logs, pick)
            for name, meta in records:  # the run's own metadata, as the recorder wrote it
                writer.write_metadata(name, meta)
            writer.write_metadata("apprentice.export", {"inputs": json.dumps([str(f) for f in files])})
    except BaseException:
        out.unlink(missing_ok=True)  # a damaged input (or Ctrl-C): no half a file under the name asked for
        raise
    if png is not None:
        if pick.scene is None:
            raise UsageError(f"--png {png}: the recording has no clock tick, so there is no scene to draw")
        from .render import render_png

        render_png(pick.scene, png)
    c = bridge.counts
    return {
        "out": str(out),
        "inputs": [str(f) for f in files],
        "messages": c.messages,
        "json_channels": c.channels,
        "scenes": c.scenes,
        "log_lines": c.logs,
        "inferences": c.inferences,
        "refused": c.refused,
        "truncated": [
            {"file": fi.path, "truncation": fi.truncation, "messages": fi.message_count} for fi in infos if fi.truncated
        ],
        "logs": str(logs) if logs is not None else None,
        "png": str(png) if png is not None else None,
    }


def run(args: argparse.Namespace) -> int:
    if args.format != "foxglove":  # argparse's choices say so first; kept for direct callers
        raise UsageError(f"unknown export format {args.format!r}")
    out = Path(args.out)
    if args.layout and not Path(args.layout).parent.is_dir():
        raise UsageError(f"--layout {args.layout}: folder {Path(args.layout).parent} does not exist")
    res = export(
        args.inputs,
        out,
        logs=_logs_folder(args),
        png=Path(args.png) if args.png else None,
        png_at_s=args.png_at,
    )
    if args.layout:
        from .layout import layout

        path = Path(args.layout)
        path.write_text(layout().to_json() + "\n")
        res["layout"] = str(path)
    for t in res["truncated"]:  # said on stderr whatever the format: the output is short of what was recorded
        print(
            f"apprentice export: note: {t['file']} is truncated ({t['truncation'] or 'no footer'}): exported the "
            f"{t['messages']} messages it holds, up to its last complete record",
            file=sys.stderr,
        )
    if args.json:
        print(json.dumps(res))
    else:
        refused = sum(res["refused"].values())
        print(
            f"wrote {out}: {res['messages']} messages on {res['json_channels']} JSON channels, "
            f"{res['scenes']} scenes (/scene, /tf), {res['inferences']} inferences (/inference), "
            f"{res['log_lines']} log lines (/log)" + (f"; {refused} payloads did not decode" if refused else "")
        )
        if res["png"]:
            print(f"drew {res['png']}")
        if res.get("layout"):
            print(f"wrote the layout {res['layout']} (Foxglove: Layouts -> Import from file)")
    sys.stdout.flush()
    return EXIT_OK
