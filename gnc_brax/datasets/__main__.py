"""``python -m gnc_brax.datasets make ...|info DATASET``: collect datasets from our own policies
(``gnc_brax.offline.collect``), or describe one. The package itself only reads and writes."""
import sys
from typing import List, Optional

from gnc_brax import datasets
from gnc_brax.errors import ConfigError, one_line


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = "python -m gnc_brax.datasets"
    try:
        if argv[:1] == ["make"]:
            from gnc_brax.offline.collect import make_main
            return make_main(argv[1:], prog=f"{prog} make")
        if argv[:1] == ["info"] and len(argv) == 2:
            print(datasets.summary(datasets.load(argv[1])))
            return 0
        if argv[:1] in (["-h"], ["--help"]):
            print(f"usage: {prog} make --env ENV --kind KIND[,KIND...] [options]  (make --help)\n"
                  f"       {prog} info DATASET")
            return 0
        raise ConfigError(f"usage: {prog} {{make ...|info DATASET}}; got {' '.join(argv)!r}")
    except ConfigError as e:
        print(f"{prog}: error: {one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    from gnc_brax.run import interrupts
    interrupts.install("python -m gnc_brax.datasets")
    interrupts.keeping("no dataset was written (a dataset appears whole or not at all)")
    sys.exit(interrupts.finish(main()))
