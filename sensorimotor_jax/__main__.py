import atexit
import logging
import os
import sys
import threading

from sensorimotor_jax import figure_worker

# Flags after which Hydra runs no single job here (a sweep, a config print, help).
NOT_A_SINGLE_RUN = frozenset({"-m", "--multirun", "-c", "--cfg", "-h", "--help", "--hydra-help", "-i", "--info",
                              "-sc", "--shell-completion", "hydra.mode=MULTIRUN"})


def is_single_run(argv: list[str]) -> bool:
    """Whether the command line ``argv`` (without the program) runs one job in this process."""
    return not NOT_A_SINGLE_RUN.intersection(a.split("=", 1)[0] if a.startswith("-") else a for a in argv)


if __name__ == "__main__" and is_single_run(sys.argv[1:]) and "run.figures=false" not in sys.argv:
    # Before Hydra, JAX's runtime or any thread: the figures' process (run.figure_processes=auto).
    figure_worker.fork_early()

from sensorimotor_jax.app import finished_single_run, main  # noqa: E402

if __name__ == "__main__":
    try:
        main()  # errors leave through sys.exit inside, with their own status
    finally:
        figure_worker.close_early()  # not taken by a run (e.g. a failed one)
    if finished_single_run():
        # Everything is written and closed by now; skip interpreter teardown (freeing modules
        # and arrays; NOTES.md v6), but not what it must do: wait for the threads still
        # running (see app._fail), then run the atexit handlers (jax.distributed's shutdown
        # among them). Not after a multirun: launchers clean up at exit.
        for thread in threading.enumerate():
            if thread is not threading.current_thread() and not thread.daemon:
                thread.join()
        atexit._run_exitfuncs()
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
