"""``python -m lidarup_jax.r2dm CKPT.pth OUTDIR``: `lidarup_jax.r2dm.convert.main`."""

import sys

from lidarup_jax.r2dm.convert import main

sys.exit(main())
