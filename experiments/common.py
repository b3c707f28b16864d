"""What the experiment scripts share: their argument parser, option checks that exit with one
line, the held-out description and the `fit` call with its one-line errors.

    p = experiment_parser("experiments.finetune", "Fine-tune ...")
    steps = option_int(args.steps, "--steps")
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lidarup_jax.checks import positive_int
from lidarup_jax.fitting.fit import fit
from lidarup_jax.model.checkpoint import CheckpointError

__all__ = ["experiment_parser", "option_int", "held_out_names", "fit_or_exit"]


def experiment_parser(module: str, description: str) -> argparse.ArgumentParser:
    """The parser of ``python -m MODULE`` (defaults shown in ``--help``)."""
    return argparse.ArgumentParser(
        prog=f"python -m {module}", description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )


def option_int(value, flag: str, minimum: int = 1):
    """`lidarup_jax.checks.positive_int` for the option ``flag`` (None passes); SystemExit with
    the one-line message when it fails."""
    if value is None:
        return None
    try:
        return positive_int(value, flag, where="error", minimum=minimum)
    except ValueError as exc:
        raise SystemExit(str(exc)) from None


def held_out_names(files, shown: int = 4) -> str:
    """The first ``shown`` file names of a held-out split, then " ..." when there are more."""
    files = list(files)
    return ", ".join(Path(f).name for f in files[:shown]) + (" ..." if len(files) > shown else "")


def fit_or_exit(config, source, workdir, **kwargs) -> dict:
    """`lidarup_jax.fitting.fit.fit` with its errors as one-line exits: unreadable checkpoints
    (``error: ...``), a non-finite loss or a bad argument (the message)."""
    try:
        return fit(config, source, workdir, **kwargs)
    except CheckpointError as exc:
        raise SystemExit(f"error: {exc}")
    except (FloatingPointError, ValueError) as exc:
        raise SystemExit(str(exc))
