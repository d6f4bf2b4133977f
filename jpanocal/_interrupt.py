"""Ctrl-C for the ``jpanocal`` command: one line and a status, at once, even inside a
compilation (issue 18). Used by :func:`jpanocal.cli.main` when it owns the process."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Callable


def exit_on_interrupt(message: Callable[[], str], status: int) -> None:
    """Make Ctrl-C end the process at once with the line ``message()`` and ``status``.

    Python runs signal handlers in the main thread between bytecodes, so a Ctrl-C during
    an XLA compilation (minutes, in C++) waits for it to finish, and the interpreter's
    shutdown with XLA's threads still running then crashed (issue 18, case 11). Instead,
    the C-level handler writes the signal to a pipe (``signal.set_wakeup_fd``) and a
    watcher thread, which runs while the main thread is in C++ (jax releases the GIL
    while compiling), prints the line and leaves with ``os._exit``: no cleanup runs, as
    after SIGKILL, which the outputs are built to survive (``jpanocal.outputs``), and
    ``--resume`` continues a calibration from its last saved state.
    """
    import signal

    if threading.current_thread() is not threading.main_thread():
        return
    try:
        r, w = os.pipe()
        os.set_blocking(w, False)
        signal.signal(signal.SIGINT, lambda *_: None)  # the watcher acts, not the main thread
        signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    except (AttributeError, OSError, ValueError):  # no pipes or wakeup fds here
        return

    def watch():
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if signal.SIGINT in data:
                flush_then_exit(status, message())

    threading.Thread(target=watch, name="jpanocal-interrupt", daemon=True).start()


def flush_then_exit(status: int, line: str) -> None:
    def flush():
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:  # noqa: BLE001, S110 - best effort before leaving
                pass

    t = threading.Thread(target=flush, daemon=True)
    t.start()
    t.join(timeout=1.0)  # never hang on a blocked stream
    # A progress bar may have left the cursor mid-line: the message starts a line.
    os.write(2, f"\n{line}\n".encode())
    os._exit(status)
