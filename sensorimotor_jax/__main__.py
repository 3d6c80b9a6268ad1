import logging
import os
import sys

from sensorimotor_jax.app import finished_single_run, main

if __name__ == "__main__":
    main()  # errors leave through sys.exit inside, with their own status
    if finished_single_run():
        # Everything is written and closed by now; skip interpreter teardown (~1 s, mostly
        # freeing modules and arrays). Not after a multirun: launchers clean up at exit.
        logging.shutdown()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
