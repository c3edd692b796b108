import os
import sys

from .driver import main

code = main()
sys.stdout.flush()
sys.stderr.flush()
os._exit(code or 0)  # (Ray's atexit hooks can hang a driver whose cluster went away)
