"""``python -m gnc_brax.inspect --eval RUN_DIR``, the same as ``train.py --eval RUN_DIR``."""
import sys

from gnc_brax.inspect.cli import main

if __name__ == "__main__":
    sys.exit(main())
