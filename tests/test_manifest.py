"""Issue 40 part 1: what we delete is what a folder's manifest names (gnc_brax/records/manifest.py),
never what a name looks like. No training here: the manifest, a comparison's folder and a
dataset maker's, each refused before anything compiles. A run folder's own cases (--overwrite,
the lock, folders from before manifests) are in test_run_safety.py."""
import json
import os

import pytest

from gnc_brax.errors import ConfigError
from gnc_brax.records import manifest, runlog


def _ours(folder, *names):
    manifest.start(folder)
    for name in names:
        runlog.atomic_write(folder / name, b"ours")


def test_an_entry_is_written_before_its_file(tmp_path, monkeypatch):
    """A write that a crash cuts leaves at most an entry for a file that never came: the
    manifest names config.json before its temporary exists."""
    manifest.start(tmp_path)
    replace = os.replace

    def crash(src, dst):
        if os.path.basename(dst) != "config.json":
            return replace(src, dst)  # the manifest's own write
        assert "config.json" in manifest.entries(tmp_path)  # already entered
        raise KeyboardInterrupt
    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        runlog.write_json(tmp_path / "config.json", {"a": 1})
    assert not (tmp_path / "config.json").exists()
    assert manifest.foreign(tmp_path) == []


@pytest.mark.parametrize("name", [
    "summary.md", "curves.png", "loss_vs_step.png", ".config.json.backup1",
    ".config.json.ABCDEFGH", "events.out.tfevents.123.myhost.mylogger", "config.json.bak",
    "1.orbax-checkpoint-tmp-5"])
def test_a_name_like_ours_is_foreign_unless_entered(tmp_path, name):
    _ours(tmp_path, "config.json", "metrics.jsonl")
    (tmp_path / name).write_text("the user's")
    assert manifest.foreign(tmp_path) == [name]
    manifest.clear(tmp_path)
    assert (tmp_path / name).read_text() == "the user's"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([manifest.NAME, name])


def test_a_torn_temporary_of_an_entry_is_ours(tmp_path):
    _ours(tmp_path, "config.json")
    manifest.enter(tmp_path, "3", "tree")
    for torn in (".config.json.k2j_3l4m", "3.orbax-checkpoint-tmp-1734"):
        (tmp_path / torn).mkdir() if "orbax" in torn else (tmp_path / torn).write_text("x")
    assert manifest.foreign(tmp_path) == []
    manifest.clear(tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == [manifest.NAME]


def test_clear_goes_into_folders_of_ours_by_their_own_manifests(tmp_path):
    _ours(tmp_path, "config.json")
    runs = manifest.subfolder(tmp_path, "runs")
    member = manifest.subfolder(runs, "beta=0_seed=0")
    _ours(member, "metrics.jsonl")
    (member / "mine.txt").write_text("the user's")
    assert manifest.foreign(tmp_path) == ["runs/beta=0_seed=0/mine.txt"]
    (member / "mine.txt").unlink()
    manifest.enter(tmp_path, "checkpoints", "tree")  # a whole tree of another library's
    (tmp_path / "checkpoints" / "1").mkdir(parents=True)
    (tmp_path / "checkpoints" / "1" / "state").write_text("orbax's")
    manifest.clear(tmp_path, keep=("config.json",))
    assert sorted(p.name for p in tmp_path.iterdir()) == [manifest.NAME, "config.json"]
    assert manifest.entries(tmp_path) == {"config.json": "file"}


def test_a_folder_without_a_manifest_is_all_foreign_unless_empty(tmp_path):
    (tmp_path / "a").mkdir()
    assert manifest.foreign(tmp_path / "a") == []
    (tmp_path / "a" / "config.json").write_text("{}")
    assert manifest.foreign(tmp_path / "a") == ["config.json"]
    assert "has no manifest" in str(manifest.refusal(tmp_path / "a", "--out", ["config.json"]))


def test_a_damaged_manifest_deletes_nothing(tmp_path):
    _ours(tmp_path, "config.json")
    (tmp_path / manifest.NAME).write_text(json.dumps({"entries": {"x": "everything"}}))
    with pytest.raises(ConfigError, match="gnc_brax_manifest"):
        manifest.clear(tmp_path)
    assert (tmp_path / "config.json").exists()


def test_writing_outside_a_kept_folder_enters_nothing(tmp_path):
    """export_onnx into the user's own folder: no manifest appears there."""
    runlog.atomic_write(tmp_path / "policy.onnx", b"model")
    assert not manifest.kept(tmp_path)


COMPARE = ["--envs", "drift", "--algos", "gnc", "--seeds", "1", "--num_timesteps", "400",
           "--flags", "--num_envs 4 --num_evals 2"]


@pytest.mark.parametrize("users", ["table.md", "table.csv", "curves_drift.png", "notes.txt"])
def test_a_comparison_never_writes_over_a_users_file(tmp_path, capsys, users):
    from gnc_brax import compare
    (tmp_path / users).write_text("the user's")
    assert compare.main(COMPARE + ["--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "nothing in it is deleted or replaced" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == [users]
    # In a comparison's own folder too: the rerun refuses what its manifest does not name.
    ours = tmp_path / "ours"
    ours.mkdir()
    manifest.start(ours)
    runlog.write_json(ours / "compare.json", {})
    (ours / users).write_text("the user's")
    assert compare.main(COMPARE + ["--out", str(ours)]) == 2
    assert f"did not write ({users})" in capsys.readouterr().err
    assert (ours / users).read_text() == "the user's"


def test_a_dataset_maker_replaces_only_a_file_it_wrote(tmp_path):
    from gnc_brax.offline.make_cli import make_main
    argv = ["--env", "point_mass", "--kind", "random", "--size", "64", "--out", str(tmp_path),
            "--overwrite"]
    (tmp_path / "point_mass-random.hdf5").write_text("the user's")
    with pytest.raises(ConfigError, match="gnc_brax did not write it"):
        make_main(argv)
    assert (tmp_path / "point_mass-random.hdf5").read_text() == "the user's"
    (tmp_path / "point_mass-random.hdf5").unlink()
    (tmp_path / ".point_mass.make.lock").write_text("the user's")
    with pytest.raises(ConfigError, match="make.lock that gnc_brax did not write"):
        make_main(argv)
    assert (tmp_path / ".point_mass.make.lock").read_text() == "the user's"


def test_a_comparison_of_a_dmc_task_keeps_its_folders_and_plot_in_its_manifests(tmp_path):
    """dmc/CartpoleSwingup's cell is cells/dmc/CartpoleSwingup/ALGO, its plot
    curves_dmc_CartpoleSwingup.png: the CPU suite's comparison of it once ended in a
    FileNotFoundError on curves_dmc/CartpoleSwingup.png, after its cells had trained."""
    from gnc_brax import compare, stats
    manifest.start(tmp_path)
    folder = compare.env_folder(tmp_path, "dmc/CartpoleSwingup")
    assert folder == tmp_path / "cells" / "dmc" / "CartpoleSwingup"
    path = compare.curves_path(tmp_path, "dmc/CartpoleSwingup")
    stats.plot_curves(path, {"gnc": {"x": [1, 2], "runs": [[0.0, 1.0]]}}, "dmc: eval return")
    assert path.parent == tmp_path and path.stat().st_size > 0
    assert manifest.foreign(tmp_path) == []
