import sys

from softpeg_jax.cli import main

sys.exit(main())
