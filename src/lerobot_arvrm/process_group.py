"""Run a command in a process group of its own, and end the whole group with the command or with
the process that started this one.

``python process_group.py <parent pid> <command> [args...]``, started by path so that it imports
nothing of the package (``job.in_own_process_group`` builds the line). The command runs in a new
session; when it exits, or when this process gets SIGTERM or SIGINT (the kernel sends SIGTERM when
the parent dies: ``PR_SET_PDEATHSIG``), every process left in its group is SIGKILLed. That reaches
what the command started and would outlive it: lerobot-train's DataLoader workers stay blocked in
their queues after a SIGKILLed lerobot-train, which ``PR_SET_PDEATHSIG`` on lerobot-train alone
cannot end. Exits with the command's status (128 + n for a command ended by signal n).
"""

import ctypes
import os
import signal
import subprocess
import sys

PR_SET_PDEATHSIG = 1
ENDING = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)


def main(argv: list[str]) -> int:
    parent, command = int(argv[0]), argv[1:]
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    group = None

    def end_group(signum=None, frame=None) -> None:
        if group is not None:
            try:
                os.killpg(group, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if signum is not None:
            os._exit(128 + signum)

    # Blocked until the group is known, so that an ending signal never leaves it behind.
    signal.pthread_sigmask(signal.SIG_BLOCK, ENDING)
    for signum in ENDING:
        signal.signal(signum, end_group)
    if os.getppid() != parent:  # the parent died before PR_SET_PDEATHSIG took effect
        return 1
    child = subprocess.Popen(
        command, start_new_session=True, preexec_fn=lambda: signal.pthread_sigmask(signal.SIG_UNBLOCK, ENDING)
    )
    group = child.pid
    signal.pthread_sigmask(signal.SIG_UNBLOCK, ENDING)
    rc = child.wait()
    end_group()  # what the command left running
    return rc if rc >= 0 else 128 - rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
