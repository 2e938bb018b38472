"""``python -m taichigran``: the command line (taichigran.cli). A Ctrl-C while it is still importing
(NumPy, Taichi, matplotlib: a second or more) exits as one during a run does: one line, status 130."""
import os
import sys

try:
    from taichigran.cli import main
except KeyboardInterrupt:
    print("taichigran: interrupted while starting; nothing was run", file=sys.stderr, flush=True)
    os._exit(130)   # not sys.exit: half-imported modules' shutdown can re-raise the interrupt (exit -2)

sys.exit(main())
