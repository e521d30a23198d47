"""`python -m simvodis_data.pipeline.cli` (and torchrun's `-m`) runs the command line."""
import sys

from .main import main

sys.exit(main())
