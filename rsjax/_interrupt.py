"""Ctrl-C for the ``rsjax`` command line, from its first instant to its last.

Python's own handling loses a Ctrl-C in three places: before the CLI's ``try`` is entered (during
``import rsjax``: a traceback), inside a garbage-collector callback (XLA's ``_xla_gc_callback``:
"Exception ignored", and the sweep runs on to exit 0), and while the main thread is inside a long
C call (an XLA compile: heard only when it returns). So, in the CLI's process only (``rsjax ...``
or ``python -m rsjax ...``; never in a program or a test that imports rsjax), installed first
thing in ``rsjax/__init__``:

- before the CLI is ready (importing, parsing), SIGINT ends the process at once: one line on
  stderr, exit status 130. Nothing has been written yet.
- once the CLI's ``try`` is entered (``arm``), SIGINT raises KeyboardInterrupt there, which the CLI
  turns into its one line and 130 after releasing the store's lock; and a watchdog thread, woken by
  the signal itself (``signal.set_wakeup_fd``, so even during a long C call), ends the process
  with the same line and 130 if that has not happened within GRACE_S, or at a second Ctrl-C.
- a KeyboardInterrupt swallowed as "unraisable" (in a gc callback or a __del__) ends the process
  at once, with the line.

Ending the process without unwinding is safe for a sweep: its store survives a SIGKILL at any
moment (every file is written under a temporary name and renamed, a chunk counts as done only
once its checksummed marker is on disk, the kernel drops the flocks of a dead process), so the
rerun of the same command resumes bit-identically.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

GRACE_S = 5.0  # after a Ctrl-C, the CLI's own unwinding gets this long before the hard exit
SWEEP_NOTE = "; the finished chunks are kept in the store, and a rerun of the same command resumes from them"

_state = {"installed": False, "armed": False, "command": None, "count": 0}
_said = threading.Lock()
_said_flag = []


def _is_cli() -> bool:
    argv = list(getattr(sys, "orig_argv", None) or [])
    if "-m" in argv:
        i = argv.index("-m")
        return i + 1 < len(argv) and argv[i + 1] == "rsjax"
    return os.path.basename(sys.argv[0] or "") == "rsjax" if sys.argv else False


def _command() -> str | None:
    if _state["command"]:
        return _state["command"]
    return next((a for a in sys.argv[1:] if not a.startswith("-")), None)


def line(command: str | None = None) -> str:
    """The one line a Ctrl-C leaves on stderr."""
    command = command or _command()
    return (
        (f"rsjax {command}: interrupted" if command else "rsjax: interrupted")
        + (SWEEP_NOTE if command == "sweep" else "")
        + "\n"
    )


def say(command: str | None = None, raw: bool = False) -> None:
    """Write the line once per process, whoever (the CLI, the handler, the watchdog) gets there
    first: to sys.stderr (the CLI, which may be redirected in a test), or ``raw`` to file
    descriptor 2 (a hard exit, from any thread, taking no lock a stuck thread may hold)."""
    with _said:
        if _said_flag and _state["installed"]:
            return
        _said_flag.append(True)
    try:
        if raw:
            os.write(2, line(command).encode())
        else:
            sys.stderr.write(line(command))
            sys.stderr.flush()
    except (OSError, ValueError):
        pass


def _hard_exit() -> None:
    say(raw=True)
    os._exit(130)


def _handler(signum, frame):
    _state["count"] += 1
    if not _state["armed"] or _state["count"] > 1:
        _hard_exit()
    raise KeyboardInterrupt


def _watch(r: int) -> None:
    timer = None
    while True:
        try:
            data = os.read(r, 64)
        except OSError:
            return
        if not data:
            return
        if signal.SIGINT not in data:
            continue
        if timer is None:
            timer = threading.Timer(GRACE_S, _hard_exit)
            timer.daemon = True
            timer.start()
        elif _state["count"] > 1:
            _hard_exit()


def _unraisable(hook):
    def unraisable(u):
        if u.exc_type is not None and issubclass(u.exc_type, KeyboardInterrupt):
            _hard_exit()  # a Ctrl-C swallowed in a gc callback or a __del__
        hook(u)

    return unraisable


def install() -> None:
    """Take over SIGINT if this process is the rsjax CLI (and this is its main thread)."""
    if _state["installed"] or not _is_cli() or threading.current_thread() is not threading.main_thread():
        return
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        return  # started with Ctrl-C ignored (nohup, a shell's background job): as Python does
    try:
        signal.signal(signal.SIGINT, _handler)
    except (ValueError, OSError):
        return
    _state["installed"] = True
    sys.unraisablehook = _unraisable(sys.unraisablehook)
    try:
        r, w = os.pipe()
        os.set_blocking(w, False)
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except (ValueError, OSError):
        return
    threading.Thread(target=_watch, args=(r,), name="rsjax-interrupt", daemon=True).start()


def arm(command: str) -> None:
    """The CLI is inside its ``try``: a Ctrl-C is a KeyboardInterrupt there from now on."""
    _state["command"] = command
    _state["armed"] = _state["installed"]


def leave() -> None:
    """The CLI has written its line for a Ctrl-C: in the CLI's process, end it now with 130.

    A plain return would do, but for a CPython quirk: a KeyboardInterrupt that left code run by
    exec() of a string (dataclasses builds its methods so, and a Ctrl-C lands there while a lazy
    import such as zarr's runs) marks the interpreter, which then ends the process by SIGINT (-2)
    whatever status the CLI returns. Nothing is left to unwind: the store's lock is released and
    every file of it is complete (see above)."""
    if not _state["installed"]:
        return
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        pass
    os._exit(130)


def disarm() -> None:
    """The CLI has left its ``try``: a Ctrl-C now ends the process at once."""
    _state["armed"] = False
