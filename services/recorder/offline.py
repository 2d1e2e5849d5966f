"""`workcell report RUN.mcap`: `workcell up`'s report and trace plot, from a recording.

    workcell report RUN.mcap [--out REPORT.json] [--plot TRACE.png]

The recording's wire messages, decoded in receive-time order, go through the same
`services.cellup.report.Recorder` that `workcell up --report` feeds live (one definition of
a re-plan, a move, a latency), with each message's recorded receive time standing in for the
moment the operator saw it.  Camera frames and G64 bus cycles are left out, as the live
operator leaves them out.  What only the live run has is missing: the processes' exits and
restarts, and the sim's contact file (the report's collisions are the recorded SIM-EVENTs).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any, Final

from protocol.codec import decode
from protocol.codes import Code
from protocol.errors import DecodeError
from protocol.messages import CONTENT_TRAJECTORY
from protocol.runtime import configure_logging
from protocol.transfer import TransferReceiver, decode_locus
from services.cellup.report import Recorder
from services.recorder.replay import Recording

log = logging.getLogger(__name__)

REPORTED: Final = frozenset(Code) - {Code.FRAME, Code.G64_REQUEST, Code.G64_REPLY}
"""What the report reads: what `workcell up`'s operator decodes."""
_TRANSFER: Final = frozenset({Code.START_OF_FILE, Code.TRAJECTORY, Code.END_OF_FILE})


def report_from(path: Path) -> tuple[dict[str, Any], Recorder]:
    """The `workcell up --report` summary of a recording (plus where it came from and how
    many of its messages did not decode), and the `Recorder` it came from (its trace).

    Raises:
        OSError, BadRecording: the file.
    """
    recording = Recording(path)
    recorder = Recorder()
    loci = TransferReceiver(CONTENT_TRAJECTORY)
    undecodable = 0
    try:
        for message in recording.messages(codes=REPORTED):
            k, rx_t = message.key, message.log_time_ns / 1e9
            try:
                msg = decode(message.payload, expected=k.code)
                recorder.offer(k, msg, rx_t)
                planned = (k.sender, k.recipient) == ("planner", "controller")
                body = loci.offer(msg, k.sender) if planned and k.code in _TRANSFER else None
                locus = decode_locus(body) if body else None
            except DecodeError as err:
                undecodable += 1
                log.debug("%s at %.3f does not decode: %s", k, rx_t, err)
                continue
            if locus is not None and locus.moves:
                recorder.locus(locus.path_id, [m.q_deg for m in locus.moves], rx_t)
    finally:
        recording.close()
    report = {**recorder.report(), "recording": str(path), "undecodable": undecodable}
    return report, recorder


def build_parser() -> argparse.ArgumentParser:
    """The `workcell report` options."""
    parser = argparse.ArgumentParser(
        prog="workcell report", description=__doc__.split("\n\n")[0] if __doc__ else None
    )
    parser.add_argument("recording", type=Path, metavar="RUN.mcap", help="the recording")
    parser.add_argument(
        "--out", type=Path, default=None, help="write the JSON report here (default: stdout)"
    )
    parser.add_argument(
        "--plot", type=Path, default=None, help="joint angles and motor currents over time (PNG)"
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    parser.add_argument("-q", "--quiet", action="store_true", help="warnings and errors only")
    return parser


def main(argv: list[str]) -> int:
    """Entry point of `workcell report`."""
    args = build_parser().parse_args(argv[1:])
    configure_logging(-1 if args.quiet else args.verbose)
    report, recorder = report_from(args.recording)
    text = json.dumps(report, indent=2, default=str)
    if args.out is None:
        print(text)
    else:
        args.out.write_text(text + "\n")
        log.info("report written to %s", args.out)
    if args.plot is not None:
        from services.cellup.plot import plot_trace  # the `plot` extra: matplotlib

        plot_trace(recorder.trace, args.plot)
        log.info("plot written to %s", args.plot)
    return 0
