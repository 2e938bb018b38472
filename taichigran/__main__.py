"""``python -m taichigran``: the command line (taichigran.cli). A Ctrl-C while it is still importing
(NumPy, Taichi, matplotlib: a second or more) exits as one during a run does: one line, status 130."""
import sys

try:
    from taichigran.cli import main
except KeyboardInterrupt:
    print("taichigran: interrupted while starting; nothing was run", file=sys.stderr)
    sys.exit(130)

sys.exit(main())
