"""One path for every run (issue 41): every entry point reaches the one host loop."""
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


class Reached(BaseException):
    """Raised by the stubbed host loop: the entry point got there (no handler catches it)."""


TINY_ONLINE = ["--env", "point_mass", "--num_envs", "2", "--num_timesteps", "64", "--num_evals",
               "1", "--batch_size", "8", "--learning_starts", "8", "--hidden_size", "8",
               "--num_eval_envs", "1", "--episode_length", "8", "--compile_cache", ""]


def test_every_entry_point_reaches_the_one_host_loop(monkeypatch, tmp_path):
    """train.py, gnc_brax.train, gnc_brax.sweep, train.py --sweep, python -m gnc_brax.compare
    and train.py --offline each run one ``HostLoop`` of ``host_loop.drive`` (the
    loop stubbed: nothing trains); and no other module drives epochs (``RunDriver`` is made in
    host_loop.py alone). Seen to fail with a single run through its own loop (the code before
    the one host loop: train.py and gnc_brax.train never entered it)."""
    import gnc_brax
    import train
    from gnc_brax import compare
    from gnc_brax.run import host_loop
    from tests.test_golden import tiny_dataset
    seen = []

    def stub(self, resume, stop_after):
        seen.append((self.kind.lone, self.kind.batched, len(self.runs), type(self.kind).__name__))
        raise Reached

    monkeypatch.setattr(host_loop.HostLoop, "run", stub)
    data = tiny_dataset(tmp_path / "tiny.hdf5")
    quiet = {"print_fn": lambda *_: None}
    calls = {
        "train.py": lambda: train.main(TINY_ONLINE + ["--out", str(tmp_path / "a")]),
        "gnc_brax.train": lambda: gnc_brax.train("point_mass", **quiet, num_envs=2,
                                                 num_timesteps=64, num_evals=1, batch_size=8,
                                                 min_replay_size=8, hidden_size=8,
                                                 num_eval_envs=1, episode_length=8),
        "gnc_brax.sweep": lambda: gnc_brax.sweep("point_mass", seeds=2, **quiet, num_envs=2,
                                                 num_timesteps=64, num_evals=1, batch_size=8,
                                                 min_replay_size=8, hidden_size=8,
                                                 num_eval_envs=1, episode_length=8),
        "train.py --sweep": lambda: train.main(TINY_ONLINE + ["--sweep", "beta=0,0.1", "--out",
                                                              str(tmp_path / "b")]),
        "compare": lambda: compare.main(["--envs", "point_mass", "--algos", "gnc,td3", "--seeds",
                                         "2", "--num_timesteps", "64", "--out",
                                         str(tmp_path / "c"), "--flags",
                                         " ".join(TINY_ONLINE[2:-2])], **quiet),
        "train.py --offline": lambda: train.main(["--offline", str(data), "--env",
                                                  "point_mass", "--num_updates", "8",
                                                  "--eval_every", "4", "--batch_size", "8",
                                                  "--hidden_size", "8", "--out",
                                                  str(tmp_path / "d"), "--compile_cache", ""]),
    }
    for name, call in calls.items():
        before = len(seen)
        with pytest.raises(Reached):
            call()
        assert len(seen) == before + 1, name  # one entry, the loop run once
    lone = [s[0] for s in seen]
    assert lone == [True, True, False, False, False, True], seen
    assert [s[1] for s in seen] == [False, False, True, True, True, True], seen  # single: unvmapped
    assert [s[3] for s in seen] == ["SingleRun", "SingleRun", "Sweep", "Sweep", "Sweep",
                                    "OfflineRuns"], seen
    drivers = [p.relative_to(ROOT) for p in (ROOT / "gnc_brax").rglob("*.py")
               if "RunDriver(" in p.read_text() and p.name != "driver.py"]
    assert drivers == [Path("gnc_brax/run/host_loop.py")], drivers


def test_a_resume_reads_each_config_json_once(monkeypatch, tmp_path):
    """Issue 53 part 3: ``train.py --resume`` reads the root's config.json once (``resumed``)
    and each sweep member's once (its check); the host loop is handed what was read or
    written, never reading one back. Seen to fail with the loop's own reads (before
    2026-12-25: the root's three times, each member's twice)."""
    import train
    from gnc_brax.records import schemas
    reads = []
    load = schemas._load
    monkeypatch.setattr(schemas, "_load", lambda path: (reads.append(Path(path)), load(path))[1])
    single, sweep = tmp_path / "single", tmp_path / "sweep"
    steps = ["--num_timesteps", "64", "--num_evals", "2", "--checkpoint_every", "1"]
    assert train.main(TINY_ONLINE + steps + ["--out", str(single)]) == 0
    assert train.main(TINY_ONLINE + steps + ["--sweep", "beta=0,0.1", "--out", str(sweep)]) == 0
    for folder in (single, sweep / "runs" / "beta=0_seed=0", sweep / "runs" / "beta=0.1_seed=0"):
        (folder / "status.json").write_text('{"finished": false}')  # as if stopped after epoch 2
    (sweep / "status.json").write_text('{"finished": false}')
    for folder in (single, sweep):
        reads.clear()
        assert train.main(["--resume", str(folder), "--compile_cache", ""]) == 0
        configs = [p for p in reads if p.name == "config.json"]
        assert len(configs) == len(set(configs)), configs  # each once
        assert folder / "config.json" in configs
    assert len(configs) == 3, configs  # the sweep's root and its two members
