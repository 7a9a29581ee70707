"""``sanm-companion log``: inspect a tlog.

    sanm-companion log summary FILE [--json] [--gap-factor 3]
    sanm-companion log plot FILE -o OUT.png
    sanm-companion log export FILE [--types PAT,...] [--nottypes PAT,...]
                              [--source-system N] [--source-component N]
                              --format csv|json [-o OUT]

Exit codes: 0 done (also for a damaged log that could be read: the summary reports
the damage); 2 the file is not a tlog or cannot be read, or the request cannot be
met (nothing matches the filters, several CSV types to stdout).
"""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["add_arguments", "run"]

EXIT_BAD_INPUT = 2


def _patterns(text: str | None) -> list[str] | None:
    if not text:
        return None
    return [p.strip() for p in text.split(",") if p.strip()]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``summary``, ``plot`` and ``export`` subcommands to ``parser``."""
    sub = parser.add_subparsers(dest="log_command", metavar="{summary,plot,export}")
    sub.required = True
    p = sub.add_parser("summary", help="what happened in the flight (text or --json)")
    p.add_argument("file", help="tlog file")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--gap-factor", type=float, default=3.0,
                   help="a state-stream step longer than this many nominal periods is a gap (default 3)")
    p = sub.add_parser("plot", help="one-page flight figure")
    p.add_argument("file", help="tlog file")
    p.add_argument("-o", "--output", required=True, help="image to write (.png, .pdf, .svg)")
    p.add_argument("--dpi", type=int, default=110)
    p = sub.add_parser("export", help="messages in SI units as CSV or JSON Lines")
    p.add_argument("file", help="tlog file")
    p.add_argument("--types", help="comma-separated fnmatch patterns of message names "
                   "(SANM and TRUTH name the project's DEBUG_FLOAT_ARRAY layouts); default all")
    p.add_argument("--nottypes", help="comma-separated patterns to leave out")
    p.add_argument("--source-system", type=int, help="only messages from this system id")
    p.add_argument("--source-component", type=int, help="only messages from this component id")
    p.add_argument("--format", choices=("csv", "json"), required=True)
    p.add_argument("-o", "--output", help="output file (CSV with several types: a stem); default stdout")


def run(args: argparse.Namespace) -> int:
    """Run one ``log`` subcommand; returns the exit code."""
    try:
        return _run(args)
    except BrokenPipeError:
        # output piped into e.g. ``head``, which closed early: not an error
        import os
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


def _run(args: argparse.Namespace) -> int:
    from sanm_companion.logs.reader import NotATlogError, read_tlog

    try:
        tlog = read_tlog(args.file)
    except NotATlogError as exc:
        print(f"sanm-companion log: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if tlog.report.damaged:
        r = tlog.report
        print(f"sanm-companion log: warning: {args.file}: damaged log, skipped {r.bytes_skipped} bytes "
              f"({len(r.damaged_regions)} damaged region(s), ~{r.bad_records} records; "
              f"truncated tail {r.truncated_tail_bytes} bytes)", file=sys.stderr)
    if args.log_command == "summary":
        from sanm_companion.logs.summary import format_summary, summarize
        s = summarize(tlog, gap_factor=args.gap_factor)
        print(json.dumps(s, indent=1) if args.json else format_summary(s))
        return 0
    if args.log_command == "plot":
        from sanm_companion.logs.plot import plot_flight
        plot_flight(tlog, args.output, dpi=args.dpi)
        print(f"wrote {args.output}")
        return 0
    if args.log_command == "export":
        from sanm_companion.logs.export import ExportError, export
        try:
            counts = export(tlog, args.format, args.output, _patterns(args.types),
                            _patterns(args.nottypes), args.source_system, args.source_component)
        except ExportError as exc:
            print(f"sanm-companion log export: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        if args.output:
            print("wrote " + ", ".join(f"{k} {n}" for k, n in counts.items()) + f" to {args.output}",
                  file=sys.stderr)
        return 0
    raise AssertionError(args.log_command)
