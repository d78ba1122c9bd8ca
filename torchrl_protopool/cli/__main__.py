"""``python -m torchrl_protopool.cli``: the ``protopool`` command."""

import sys

from torchrl_protopool.cli import main

if __name__ == "__main__":
    sys.exit(main())
