"""What the training scripts with a work directory share: their one error type, the resume
check against the settings a checkpoint was trained with, and the train / validate / export
dispatch of their ``main``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Callable

from lidarup_jax.model.checkpoint import read_meta


class RunError(Exception):
    """A bad argument or run directory; ``main`` prints it as one line and exits 2."""


def check_resume(ckpt_dir: Path, step: int, meta: dict) -> None:
    """Refuse to continue checkpoint ``step`` of ``ckpt_dir`` with settings other than those it
    was saved with (``extra["run"]`` of its metadata; ``meta`` the current ones)."""
    saved = (read_meta(ckpt_dir, step).get("extra") or {}).get("run")
    if saved is not None and saved != meta:
        diff = {k: (saved.get(k), v) for k, v in meta.items() if saved.get(k) != v}
        raise RunError(f"{ckpt_dir} step {step} was trained with other settings {diff} (saved, now); use another --workdir")


def dispatch(prog: str, args, *, train: Callable, validate: Callable, export: Callable, log=print) -> int:
    """Run ``export`` if ``args.export``, else ``validate`` if ``args.validate``, else ``train``;
    a RunError or ValueError becomes ``prog: message`` on stderr and exit status 2."""
    try:
        if args.export:
            export(args, log=log)
        elif args.validate:
            validate(args, log=log)
        else:
            train(args, log=log)
    except (RunError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return 0
