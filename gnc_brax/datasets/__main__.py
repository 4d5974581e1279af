"""``python -m gnc_brax.datasets make ...|info DATASET``: collect datasets from our own policies
(``gnc_brax.offline.make_cli``), or describe one. The package itself only reads and writes."""
import sys
from typing import List, Optional

from gnc_brax.records import datasets
from gnc_brax.errors import ConfigError, one_line


INFO_USAGE = "DATASET [--json]"


def info(argv: List[str], prog: str) -> int:
    """A dataset's summary, or with --json its record and what it holds, as one JSON object."""
    if argv in (["-h"], ["--help"]):
        print(f"usage: {prog} {INFO_USAGE}\n\nDescribe a dataset: its size, episodes and "
              f"record (the attributes that remake it); --json prints them as JSON.")
        return 0
    paths = [a for a in argv if a != "--json"]
    unknown = [a for a in paths if a.startswith("--")]
    if len(paths) != 1 or unknown:
        raise ConfigError(f"usage: {prog} {INFO_USAGE}; got {' '.join(argv)!r}")
    data = datasets.load(paths[0])
    if "--json" in argv:
        import json
        returns = datasets.episode_returns(data)
        print(json.dumps({"path": paths[0], "transitions": len(data), "obs_size": data.obs_size,
                          "action_size": data.action_size,
                          "terminals": int(data.terminals.sum()),
                          "timeouts": int(data.timeouts.sum()), "episodes": len(returns),
                          "episode_return_mean": float(returns.mean()) if len(returns) else None,
                          "episode_return_std": float(returns.std()) if len(returns) else None,
                          "record": data.metadata}, indent=1, sort_keys=True))
    else:
        print(datasets.summary(data))
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    prog = "python -m gnc_brax.datasets"
    try:
        if argv[:1] == ["make"]:
            from gnc_brax.offline.make_cli import make_main  # lazy: mujoco
            return make_main(argv[1:], prog=f"{prog} make")
        if argv[:1] == ["info"]:
            return info(argv[1:], f"{prog} info")
        if argv[:1] in (["-h"], ["--help"]):
            print(f"usage: {prog} make --env ENV --kind KIND[,KIND...] [options]  (make --help)\n"
                  f"       {prog} info {INFO_USAGE}")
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
