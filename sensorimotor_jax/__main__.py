import logging
import os
import sys

from sensorimotor_jax.app import main

if __name__ == "__main__":
    main()  # errors leave through sys.exit inside, with their own status
    # Everything is written and closed by now; skip interpreter teardown (~1 s, mostly
    # stopping numba's and XLA's thread pools and freeing the arrays).
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
