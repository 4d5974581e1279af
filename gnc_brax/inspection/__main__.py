"""``python -m gnc_brax.inspection --eval RUN_DIR``, the same as ``train.py --eval RUN_DIR``."""
import sys

from gnc_brax.inspection.cli import main

if __name__ == "__main__":
    sys.exit(main(prog="python -m gnc_brax.inspection"))
