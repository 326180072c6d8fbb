# SPDX-License-Identifier: GPL-3.0-or-later
"""The command line: one argparse handler for the console script ``spectral-brdf`` and for
``blender --background --command spectral_brdf ...``.

Heavy imports happen inside the sub-command handlers so that ``--help`` is instant and the
Blender CLI registration costs nothing at start-up.
"""

from __future__ import annotations

import argparse
import errno
import os
import signal
import sys
from pathlib import Path
import threading

from .errors import InputError

EXIT_OK = 0
EXIT_INPUT_ERROR = 2  # the user's input is wrong, or the disk is full (message on stderr)
EXIT_BROKEN_PIPE = 1  # stdout was closed before everything was printed
EXIT_SIGNAL_BASE = 128  # interrupted by signal N: exit 128 + N (130 Ctrl-C, 143 SIGTERM)
_DISK_FULL = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived: unwinds like KeyboardInterrupt, so that every writer's
    ``except BaseException`` / ``finally`` removes its temporary files."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = int(signum)


def _raise_interrupted(signum, _frame):
    raise Interrupted(signum)


class _SignalsCleanUp:
    """While active (main thread only), SIGINT and SIGTERM raise :class:`Interrupted`."""

    def __enter__(self):
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    self._old[sig] = signal.signal(sig, _raise_interrupted)
                except (ValueError, OSError):  # not allowed here (embedded interpreter)
                    pass
        return self

    def __exit__(self, *exc):
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        return False


def _cmd_info(args: argparse.Namespace) -> int:
    from .io.info import describe

    print(describe(args.file))
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace) -> int:
    from .folders import check_demo_target
    from .synthetic.generate import run_demo

    check_demo_target(args.outdir)  # a user's own survey folder is never overwritten

    return run_demo(args.outdir, size=args.size, seed=args.seed, noise=not args.no_noise,
                    run_pipeline=not args.generate_only, realistic=args.realistic)


def run_survey_cli(survey_path, out, overwrite: bool = False, scheduler=None,
                   lean: bool = False, normals: str = "knn") -> int:
    """``spectral-brdf run``: run, print the tables and the validation, return the status.

    ``scheduler`` is a :class:`.scheduler.SchedulerSpec` (None: serial); ``lean`` drops the
    results folder's ``state/`` (then it cannot be merged); ``normals`` is
    :attr:`.pipeline.PipelineOptions.normals`.
    """
    def progress(fraction, message, _last=[-1.0]):
        if fraction - _last[0] >= 0.1 or fraction >= 1.0:
            _last[0] = fraction
            print(f"[{fraction * 100:5.1f} %] {message}", file=sys.stderr)

    from .pipeline import PipelineOptions, run_survey
    from .results import print_tables

    summary = run_survey(survey_path, out, overwrite=overwrite, progress=progress,
                         scheduler=scheduler, keep_state=not lean,
                         options=PipelineOptions(normals=normals))
    print_tables(summary)
    print(f"results written to {Path(out).resolve()}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from .scheduler import check_available, parse_scheduler

    scheduler = parse_scheduler(args.scheduler)  # before anything else: a typo costs nothing
    check_available(scheduler)  # processes / tcp:// without dask: one line, now
    save_blend = (args.hooks or {}).get("save_blend")
    if args.blend and save_blend is None:
        raise InputError(args.blend, "--blend needs Blender: run it as 'blender --background "
                         "--command spectral_brdf run SURVEY --out DIR --blend FILE'")
    status = run_survey_cli(args.survey, args.out, overwrite=args.overwrite,
                            scheduler=scheduler, lean=args.lean, normals=args.normals)
    if status == EXIT_OK and args.blend:
        save_blend(args.survey, args.out, args.blend)
        print(f"scene saved to {args.blend}")
    return status


def _cmd_merge(args: argparse.Namespace) -> int:
    from .merge import merge_results, parse_material_map
    from .results import print_tables

    def progress(fraction, message, _last=[-1.0]):
        if fraction - _last[0] >= 0.1 or fraction >= 1.0:
            _last[0] = fraction
            print(f"[{fraction * 100:5.1f} %] {message}", file=sys.stderr)

    summary = merge_results(args.results, args.out, material_map=parse_material_map(args.material),
                            overwrite=args.overwrite, progress=progress)
    print_tables(summary)
    print(f"{len(args.results)} results folders merged into {Path(args.out).resolve()}")
    return EXIT_OK


def _cmd_export(args: argparse.Namespace) -> int:
    from .export import export_results

    written = export_results(args.results, args.format, args.out, material=args.material,
                             band_nm=args.band)
    for path in written:
        print(path)
    return EXIT_OK


def build_parser(prog: str = "spectral-brdf") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=prog,
        description="Measured spectral BRDFs from UAV hyperspectral surveys (Jurado et al. 2021).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("info", help="describe what the readers see in a data file")
    p.add_argument("file", help="ENVI .hdr/.sli, GeoTIFF, LAS/LAZ, PLY, XYZ/CSV, spectrum file")
    p.set_defaults(handler=_cmd_info)

    p = sub.add_parser("demo", help="generate the synthetic demo survey and run the pipeline on it")
    p.add_argument("outdir", help="folder to write the survey (and its results) into")
    p.add_argument("--size", default="demo", choices=("tiny", "demo", "paper"),
                   help="survey size: tiny (tests), demo (default, seconds), paper (Table 1 scale)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--no-noise", action="store_true", help="switch all simulated noise off")
    p.add_argument("--generate-only", action="store_true", help="write the survey, do not run it")
    p.add_argument("--realistic", action="store_true",
                   help="the variant written as a real survey: physical sky, two flights timed "
                        "by the clock, radiance and reflectance int16 BIP swaths with bad bands "
                        "and ignored pixels, a trajectory, holes in the cloud")
    p.set_defaults(handler=_cmd_demo)

    p = sub.add_parser("run", help="run the acquisition pipeline on a survey.toml")
    p.add_argument("survey", help="survey description (survey.toml)")
    p.add_argument("--out", required=True, help="results folder (written atomically)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results folder")
    p.add_argument("--blend", metavar="FILE",
                   help="also save a .blend with the imported survey and results (Blender only)")
    p.add_argument("--scheduler", default="serial", metavar="SPEC",
                   help="where the blocks of rows are computed: serial (default), threads[:N], "
                        "processes[:N] (dask LocalCluster) or tcp://host:port (a running dask "
                        "scheduler whose workers see the same files); docs/PIPELINE.md")
    p.add_argument("--lean", action="store_true",
                   help="do not keep the run's state/ (its reductions and every sample, ~4 x "
                        "bands bytes a sample): smaller, but it cannot be merged")
    p.add_argument("--normals", choices=("knn", "cells"), default="knn",
                   help="knn (default): a kNN-PCA normal per sample; cells: one normal per DSM "
                        "cell from moment images, faster on long swaths (docs/GEOMETRY.md)")
    p.set_defaults(handler=_cmd_run)

    p = sub.add_parser("merge", help="merge results folders of runs of one campaign into one "
                                     "(docs/PIPELINE.md, 'Campaign merge')")
    p.add_argument("results", nargs="+", metavar="RESULTS",
                   help="results folders (with their state/), merged in this order")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="merged results folder (written atomically)")
    p.add_argument("--material", action="append", default=[], metavar="OLD=NEW",
                   help="merge a folder's material OLD under the name NEW (repeatable)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results folder")
    p.set_defaults(handler=_cmd_merge)

    p = sub.add_parser("export", help="export the measured BRDFs of a results folder "
                                      "(tekari, merl, mitsuba, materialx, usd; docs/EXPORT.md)")
    p.add_argument("results", help="results folder (spectral-brdf run ... --out DIR)")
    # Not argparse choices: an unknown format is an InputError (one line, exit 2) like any
    # other bad input, and the list lives in core.export.FORMATS (imported lazily).
    p.add_argument("--format", required=True, metavar="FORMAT",
                   help="tekari, merl, mitsuba, materialx or usd")
    p.add_argument("--material", metavar="NAME", help="one material (name or slug); default all")
    p.add_argument("--band", type=float, metavar="NM",
                   help="tekari: one-band files at this band instead of luminance; "
                        "merl: a grey table of this band")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created if missing)")
    p.set_defaults(handler=_cmd_export)
    return parser


def main(argv: list[str] | None = None, prog: str = "spectral-brdf", hooks: dict | None = None) -> int:
    """Run the command line; return the exit status (never raises for a user's mistake).

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default: ``sys.argv[1:]``).
    prog : str
        Program name in messages.
    hooks : dict, optional
        Host-specific callbacks; inside Blender ``{"save_blend": fn(survey, out, blend)}``
        implements ``run --blend``. The console script has none.
    """
    parser = build_parser(prog)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one-line usage error
        return int(exc.code or 0)
    args.hooks = hooks
    try:
        with _SignalsCleanUp():
            return int(args.handler(args) or EXIT_OK)
    except InputError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except (Interrupted, KeyboardInterrupt) as exc:
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        name = signal.Signals(signum).name
        print(f"{prog}: interrupted ({name}); stopped, temporary files removed",
              file=sys.stderr)
        return EXIT_SIGNAL_BASE + int(signum)
    except BrokenPipeError:
        # The reader of stdout went away (``spectral-brdf info FILE | head``): stop quietly.
        # stdout is pointed at the null device so that the interpreter's final flush does
        # not raise the same error again (the recipe of the Python documentation, "Note on
        # SIGPIPE").
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except OSError as exc:
        if exc.errno not in _DISK_FULL:
            raise
        where = exc.filename or "the output folder"
        print(f"{prog}: error: {where}: no space left on the disk ({exc.strerror or exc}); "
              "temporary files removed, no results written: free some space or choose another "
              "--out", file=sys.stderr)
        return EXIT_INPUT_ERROR


if __name__ == "__main__":
    sys.exit(main())
