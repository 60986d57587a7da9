"""The ``rsjax`` command line: a thin layer over the API (rsjax.cli._commands), with one parser
(_parser), one formatter per subcommand (_format) and shared writers (_output). Bad input exits
with status 2 and one line on stderr naming the flag; a computed metric with no value exits 1."""

from __future__ import annotations

import logging
import os
import sys
import warnings

from ._parser import ALIASES, FLAG_OF, build_parser

__all__ = ["main", "build_parser"]


class _Stderr(logging.StreamHandler):
    """A handler writing to whatever sys.stderr is when a record is emitted (not the stream of the
    first call), so that main() called again in one process, with stderr redirected, is heard."""

    _rsjax_cli = True  # the mark main() looks for, so that it adds one such handler per process

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def _logging(a) -> None:
    """Notes and progress go to stderr through the "rsjax" logger: -q shows errors only, -v debug."""
    level = logging.ERROR if a.quiet else logging.DEBUG if a.verbose else logging.INFO
    log = logging.getLogger("rsjax")
    log.setLevel(level)
    if not any(getattr(h, "_rsjax_cli", False) for h in log.handlers):
        h = _Stderr()
        h.setFormatter(logging.Formatter("%(message)s"))
        log.addHandler(h)
        log.propagate = False
    # with --json, stdout carries the JSON alone; notes still go to stderr. Warnings (from the API)
    # are one line each, as the notes are, not a source line (-q hides them)
    warnings.formatwarning = lambda message, category, *args, **kwargs: f"warning: {message}\n"
    if a.quiet:
        warnings.simplefilter("ignore")


def _flag_message(msg: str, argv) -> str:
    """ "k_u: must be ..." -> "--k-u (k_u): must be ...", naming the flag as the user wrote it
    (an old spelling such as --ku where that was given); other names (TOML keys) unchanged."""
    name = msg.split(":", 1)[0]
    if name in FLAG_OF and ":" in msg:
        flag = FLAG_OF[name]
        typed = [a.split("=", 1)[0] for a in argv]
        flag = next((old for old in ALIASES.get(flag, ()) if old in typed), flag)
        return f"{flag} ({name}):" + msg.split(":", 1)[1]
    return msg


def main(argv=None) -> int:
    # the CLI only writes figure files: never open a window, whatever the user's default backend
    os.environ.setdefault("MPLBACKEND", "Agg")
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # a bare ``rsjax``: the usage, and exit 2 as for any bad input
        parser.print_help(sys.stderr)
        return 2
    _logging(args)
    from .. import _interrupt

    _interrupt.arm(args.command)
    try:
        return _run(args, argv)
    except KeyboardInterrupt:  # raised before _run's own handler was reached, or within it
        _interrupt.say(args.command)
        _interrupt.leave()
        return 130
    finally:
        _interrupt.disarm()


def _run(args, argv) -> int:
    from .. import _interrupt
    from .._gradient import NonFiniteMetric
    from .._runtime import enable_compilation_cache, use_all_cores
    from .._sweep._executors import ChunkFailed
    from ._output import check_destinations

    try:
        check_destinations(args)
        use_all_cores()
        if args.command != "bench":  # bench measures cold compiles in fresh processes
            enable_compilation_cache()
        args.fn(args)
    except NonFiniteMetric as e:  # computed, but no number came out: status 1, one line why
        msg = str(e).splitlines()[0]
        for name, value in e.suggestion.items():  # the API's "tf=450 should do" as a flag
            msg = msg.replace(f"{name}={value:g} should do", f"{FLAG_OF[name]} {value:g} should do")
        sys.stderr.write(f"rsjax {args.command}: error: {msg}\n")
        return 1
    except ValueError as e:
        msg = str(e).splitlines()[0] if str(e) else "invalid input"
        sys.stderr.write(
            f"rsjax {args.command}: error: {_flag_message(msg, sys.argv[1:] if argv is None else argv)}\n"
        )
        return 2
    except KeyboardInterrupt:  # one line, whoever writes it (see rsjax._interrupt)
        sys.stderr.flush()
        _interrupt.say(args.command)
        _interrupt.leave()
        return 130
    except (OSError, ChunkFailed) as e:  # a full disk, a lost store, a chunk that kills workers
        msg = e.strerror if isinstance(e, OSError) and e.strerror else str(e)  # it says what is kept
        name = getattr(e, "filename", None)
        if name is not None and str(name) not in msg:  # "No space left on device": where
            msg = f"{msg}: {name}"
        sys.stderr.write(f"rsjax {args.command}: error: {msg}\n")
        return 1
    except Exception as e:  # a bug, or a failure no check foresaw: one line; -v shows where
        if args.verbose:
            raise
        sys.stderr.write(
            f"rsjax {args.command}: error: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''} "
            "(rerun with -v for the traceback)\n"
        )
        return 1
    return 0
