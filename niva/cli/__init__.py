"""The single ``niva`` command line: one sub-command per job.

Each sub-command is a module of this package with two functions: ``add_arguments(parser: argparse.ArgumentParser)
-> None`` and ``run(args: argparse.Namespace) -> int``, which parses nothing itself: it calls a typed job function
of ``niva.jobs`` (the same one a notebook calls) and prints its result. Option groups several commands share are in
:mod:`niva.cli.options`, the argument types in :mod:`niva.cli.argtypes`. Modules are imported only when their
command runs, so ``niva --help`` stays fast and a heavy import (TensorFlow, PyTorch) is paid only by the commands
that need it.

Errors follow one convention (:mod:`niva.errors`): a known error (a :class:`~niva.errors.NivaError`, a missing file)
prints one line ``niva COMMAND: error: ...`` naming the file / scenario / field and what to do, and exits 2;
``--debug`` (anywhere on the line, or ``NIVA_DEBUG=1``) shows the traceback instead. A job's own verdict
(:class:`~niva.errors.JobFailed`) prints ``niva COMMAND: ...`` with its exit code. Ctrl-C exits 130.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from niva.cli.log_setup import configure_logging, split_level_flags
from niva.errors import USER_ERROR_EXIT, JobFailed, NivaError, one_line

# name -> (module under niva.cli, one-line help). The one registry of commands.
COMMANDS: dict[str, tuple[str, str]] = {
    "inspect": ("inspect", "Print a summary of each scenario in WOMD Scenario TFRecord files."),
    "preprocess": ("preprocess", "Convert Scenario TFRecord shards into the fast training cache."),
    "synth": ("synth", "Generate synthetic WOMD-format Scenario shards (the embedded default data set)."),
    "rollout": ("rollout", "Roll out a policy (32 closed-loop rollouts per scenario) and write ScenarioRollouts."),
    "evaluate": ("evaluate", "Score rollouts with the official WOSAC metrics (or the fast engine)."),
    "eval-val": ("eval_val", "Generate data if needed, roll out every policy on validation, score, tabulate."),
    "package": ("package", "Package rollouts into a leaderboard-ready SimAgentsChallengeSubmission archive."),
    "validate-submission": ("validate_submission", "Check a submission archive before upload."),
    "submit-test": ("submit_test", "Roll out a policy on the test split and write a validated submission archive."),
    "leaderboard": ("leaderboard", "Build reports/leaderboard.{md,tex,csv} from evaluation runs."),
    "plot": ("plot", "Plot the map, history, rollouts and logged future of scenarios."),
    "model-info": ("model_info", "Print NIVA's parameter count per module."),
    "train": ("train", "Train NIVA by variational EM (single process or torchrun)."),
    "ablation": ("ablation", "Run an ablation job spec from bench/ablations/ (resumable) and write its tables."),
    "control-study": ("control_study", "Measure intention / style control against the synthetic ground truth "
                      "(resumable) -> reports/control/."),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="niva",
        description="NIVA-Sim: closed-loop probabilistic traffic simulation and the WOSAC benchmark harness.",
        epilog="Add --debug to any command to see the traceback of an error instead of its one-line message.",
    )
    parser.add_argument("--quiet", action="store_true", help="log warnings and errors only (before the command)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages too (before the command)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _command_parser(name: str) -> argparse.ArgumentParser:
    module_name, help_text = COMMANDS[name]
    module = importlib.import_module(f"niva.cli.{module_name}")
    parser = argparse.ArgumentParser(prog=f"niva {name}", description=help_text)
    module.add_arguments(parser)
    parser.set_defaults(_run=module.run)
    return parser


def _skip_hint(exc: BaseException, parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The one place that suggests --skip-corrupt: for a corrupt record, in a command that has it, not given."""
    from niva.data.tfrecord import CorruptRecordError  # only now: `niva --help` imports no data code

    if (isinstance(exc, CorruptRecordError) and "--skip-corrupt" in parser._option_string_actions
            and not getattr(args, "skip_corrupt", False)):
        return " (rerun with --skip-corrupt to skip it)"
    return ""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("NIVA_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != "--debug"]
    level, argv = split_level_flags(argv)  # niva [--quiet | -v] COMMAND ...
    configure_logging(level)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        parser = build_parser()
        if argv and argv[0] not in ("-h", "--help"):
            parser.error(f"unknown command {argv[0]!r}; choose from: {', '.join(COMMANDS)}")
        parser.print_help()
        return 0 if argv else 2
    parser = _command_parser(argv[0])
    args = parser.parse_args(argv[1:])
    try:
        return int(args._run(args) or 0)
    except JobFailed as exc:
        print(f"niva {argv[0]}: {exc}", file=sys.stderr)
        return exc.exit_code
    except (NivaError, FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        if debug:
            raise
        print(f"niva {argv[0]}: error: {one_line(exc)}{_skip_hint(exc, parser, args)} (--debug for the traceback)",
              file=sys.stderr)
        return USER_ERROR_EXIT
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"niva {argv[0]}: interrupted", file=sys.stderr)
        return 130
