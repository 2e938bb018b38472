"""``python -m taichigran``: the command line (taichigran.cli). A Ctrl-C while it is still importing
(NumPy, Taichi, matplotlib: a second or more) exits as one during a run does: one line, status 130,
whatever a library makes of the interrupt (Taichi's import of its shared object turns it into an
ImportError of its own; its kernel decorator swallows it in a bare `except`)."""
import os
import signal
import sys

_ctrl_c = []


def _on_ctrl_c(signum, frame):
    _ctrl_c.append(signum)
    raise KeyboardInterrupt


def _interrupted():
    print("taichigran: interrupted while starting; nothing was run", file=sys.stderr, flush=True)
    os._exit(130)   # not sys.exit: half-imported modules' shutdown can re-raise the interrupt (exit -2)


signal.signal(signal.SIGINT, _on_ctrl_c)
try:
    from taichigran.cli import main
except BaseException as error:
    if not (_ctrl_c or isinstance(error, KeyboardInterrupt)):
        raise
    _interrupted()
if _ctrl_c:         # an interrupt that a library swallowed (Taichi's kernel decorator: a bare `except`)
    _interrupted()
signal.signal(signal.SIGINT, signal.default_int_handler)

sys.exit(main())
