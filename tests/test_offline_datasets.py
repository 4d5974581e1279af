"""Offline datasets: the D4RL layout round-trips, Minari folders load, bad files are one line and
exit code 2, and the pieces of ``make`` (collection order, medium choice, replay history)."""
import contextlib
import json
import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import make as make_env
from envs.wrappers import VecEnv
from gnc_brax.records import datasets
from gnc_brax.config import ConfigError
from gnc_brax.records.datasets import Dataset, DatasetError
from gnc_brax.datasets.__main__ import main as datasets_main
from gnc_brax.types import Transition
from gnc_brax.offline import cli
from gnc_brax.offline.collect import (ReplayHistory, as_dataset, choose_expert, choose_medium,
                                      collect)


def toy(n=12, obs=4, act=2, seed=0) -> Dataset:
    """Two episodes: one ends in a termination at row 4, one in a time limit at row 9; rows
    10-11 are an episode still running."""
    rng = np.random.default_rng(seed)
    terminals = np.zeros(n, bool)
    timeouts = np.zeros(n, bool)
    terminals[4], timeouts[9] = True, True
    return Dataset(observations=rng.normal(size=(n, obs)).astype(np.float32),
                   actions=rng.uniform(-1, 1, (n, act)).astype(np.float32),
                   rewards=np.arange(n, dtype=np.float32),
                   next_observations=rng.normal(size=(n, obs)).astype(np.float32),
                   terminals=terminals, timeouts=timeouts,
                   metadata=dict(env="point_mass", env_version="point_mass (test)",
                                 policy="toy", policy_return=12.5, ref_random_return=40.0,
                                 ref_expert_return=95.0))


def write_raw(path, **arrays):
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
        f.attrs["env"] = "point_mass"
    return str(path)


@contextlib.contextmanager
def umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def raw_fields(data: Dataset) -> dict:
    return {k: getattr(data, k) for k in datasets.FLOAT_FIELDS + datasets.FLAG_FIELDS}


def test_hdf5_round_trip_keeps_every_field(tmp_path):
    data = toy()
    with umask(0o022):
        path = datasets.save(tmp_path / "toy.hdf5", data)
    assert path.stat().st_mode & 0o777 == 0o644  # the user's umask, not a temporary file's 0600
    back = datasets.load(path, obs_size=4, action_size=2)
    for name in datasets.FLOAT_FIELDS + datasets.FLAG_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name), err_msg=name)
        assert getattr(back, name).dtype == getattr(data, name).dtype, name
    assert back.metadata == data.metadata
    # Terminals and timeouts stay apart: one is a true end, the other a time limit.
    assert np.flatnonzero(back.terminals).tolist() == [4]
    assert np.flatnonzero(back.timeouts).tolist() == [9]
    with h5py.File(path) as f:  # the D4RL layout itself, readable without our code
        assert set(f.keys()) == {"observations", "actions", "rewards", "next_observations",
                                 "terminals", "timeouts"}
        assert f["terminals"].dtype == bool and f["rewards"].shape == (12,)


@pytest.mark.parametrize("edit, message", [
    (lambda f: f["rewards"].__setitem__(0, 99.0), "do not match the sha256 its record holds"),
    (lambda f: f.attrs.__setitem__("transitions", 11), "its record says 11 transitions but it "
                                                       "holds 12"),
], ids=["a row edited", "the size edited"])
def test_a_dataset_changed_after_it_was_made_is_refused(edit, message, tmp_path, capsys):
    """save records the size and checksum of what it wrote; one row edited afterwards, or the
    record's size, and every load (train.py --offline too) refuses the file in one line."""
    path = datasets.save(tmp_path / "toy.hdf5", toy())
    datasets.load(path)  # as written: accepted
    with h5py.File(path, "r+") as f:
        edit(f)
    with pytest.raises(DatasetError, match=message):
        datasets.load(path)
    assert cli.main(["--offline", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


def episodes_toy() -> Dataset:
    """Three whole episodes (ends at rows 4, 9, 11) whose next observations are the next rows'."""
    data = toy()
    states = np.random.default_rng(1).normal(size=(13, 4)).astype(np.float32)
    data.observations, data.next_observations = states[:-1].copy(), states[1:].copy()
    data.timeouts[11] = True
    for end in (4, 9):  # an episode's last next state is not the next episode's first
        data.next_observations[end] = states[end + 1] + 10
    return data


def test_minari_layout_round_trips_and_keeps_the_record(tmp_path):
    data = episodes_toy()
    with umask(0o027):
        folder = datasets.save_minari(tmp_path / "toy-medium", data)
    assert folder.stat().st_mode & 0o777 == 0o750  # the umask's, not a temporary folder's 0700
    with h5py.File(folder / "data" / "main_data.hdf5") as f:  # Minari's own layout
        assert sorted(f.keys()) == ["episode_0", "episode_1", "episode_2"]
        assert f["episode_1"]["observations"].shape == (6, 4)  # T + 1 for T = 5 steps
    meta = json.loads((folder / "data" / "metadata.json").read_text())
    assert meta["total_episodes"] == 3 and meta["total_steps"] == 12
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (40.0, 95.0)
    back = datasets.load(folder, obs_size=4, action_size=2)
    for name in datasets.FLOAT_FIELDS + datasets.FLAG_FIELDS:
        np.testing.assert_array_equal(getattr(back, name), getattr(data, name), err_msg=name)
    assert back.metadata["sha256"] == datasets.checksum(data)
    with h5py.File(folder / "data" / "main_data.hdf5", "r+") as f:
        f["episode_2"]["rewards"][0] = 5.0  # changed after it was made: refused by its record
    with pytest.raises(DatasetError, match="do not match the sha256"):
        datasets.load(folder)


def test_minari_layout_refuses_what_it_cannot_hold(tmp_path):
    with pytest.raises(DatasetError, match="its last episode has no end"):
        datasets.save_minari(tmp_path / "a", toy())  # rows 10-11 still running
    broken = episodes_toy()
    broken.next_observations[2] += 1.0
    with pytest.raises(DatasetError, match="next_observations are not the next rows'"):
        datasets.save_minari(tmp_path / "b", broken)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_info_json_prints_the_record(tmp_path, capsys):
    path = datasets.save(tmp_path / "toy.hdf5", toy())
    assert datasets_main(["info", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["transitions"] == 12 and out["episodes"] == 2
    assert out["record"]["sha256"] == datasets.checksum(datasets.load(path))
    assert out["record"]["ref_expert_return"] == 95.0
    assert datasets_main(["info", "--help"]) == 0 and "usage:" in capsys.readouterr().out


def test_episode_returns_end_at_terminals_and_timeouts():
    np.testing.assert_allclose(datasets.episode_returns(toy()), [0 + 1 + 2 + 3 + 4,
                                                                 5 + 6 + 7 + 8 + 9])


@pytest.mark.parametrize("ret, random, expert, score", [
    (95.0, 40.0, 95.0, 100.0), (40.0, 40.0, 95.0, 0.0), (67.5, 40.0, 95.0, 50.0),
    (12.5, 40.0, 95.0, -50.0), (3000.0, -20.0, 3180.0, 94.375)])
def test_normalized_score(ret, random, expert, score):
    assert datasets.normalized_score(ret, random, expert) == pytest.approx(score)


def test_normalized_score_without_references_is_nan():
    assert np.isnan(datasets.normalized_score(50.0, None, 95.0))
    assert np.isnan(datasets.normalized_score(50.0, 40.0, 40.0))


def test_minari_folder_loads_as_flat_transitions(tmp_path):
    root = tmp_path / "pm-v0"
    (root / "data").mkdir(parents=True)
    rng = np.random.default_rng(1)
    lengths = (3, 5)
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, steps in enumerate(lengths):
            g = f.create_group(f"episode_{i}")
            g["observations"] = rng.normal(size=(steps + 1, 4)).astype(np.float32)
            g["actions"] = rng.uniform(-1, 1, (steps, 2)).astype(np.float32)
            g["rewards"] = np.ones(steps, np.float32) * (i + 1)
            g["terminations"] = np.eye(steps, dtype=bool)[-1] if i == 0 else np.zeros(steps, bool)
            g["truncations"] = np.zeros(steps, bool) if i == 0 else np.eye(steps, dtype=bool)[-1]
    (root / "data" / "metadata.json").write_text(json.dumps(
        {"dataset_id": "pm-v0", "ref_min_score": 40.0, "ref_max_score": 95.0,
         "env_spec": json.dumps({"id": "Point_Mass-v1"})}))
    data = datasets.load(root, obs_size=4, action_size=2)
    assert len(data) == 8
    with h5py.File(root / "data" / "main_data.hdf5") as f:
        np.testing.assert_array_equal(data.observations[:3], f["episode_0/observations"][:-1])
        np.testing.assert_array_equal(data.next_observations[:3], f["episode_0/observations"][1:])
        np.testing.assert_array_equal(data.next_observations[3:], f["episode_1/observations"][1:])
    assert np.flatnonzero(data.terminals).tolist() == [2]
    assert np.flatnonzero(data.timeouts).tolist() == [7]
    assert data.metadata["env"] == "point_mass"
    assert (data.metadata["ref_random_return"], data.metadata["ref_expert_return"]) == (40, 95)
    np.testing.assert_allclose(datasets.episode_returns(data), [3.0, 10.0])


def test_d4rl_metadata_group_is_read(tmp_path):
    path = write_raw(tmp_path / "d4rl.hdf5", **raw_fields(toy()))
    with h5py.File(path, "a") as f:
        f["metadata/algorithm"] = "SAC"
        f["metadata/policy/nonlinearity"] = "relu"
    meta = datasets.load(path).metadata
    assert meta["metadata/algorithm"] == "SAC" and meta["metadata/policy/nonlinearity"] == "relu"


def test_minari_episode_of_the_wrong_length_is_refused(tmp_path):
    with h5py.File(tmp_path / "main_data.hdf5", "w") as f:
        g = f.create_group("episode_0")
        g["observations"] = np.zeros((3, 4), np.float32)  # needs 4 = T + 1
        g["actions"] = np.zeros((3, 2), np.float32)
        for key in ("rewards", "terminations", "truncations"):
            g[key] = np.zeros(3)
    with pytest.raises(DatasetError, match=r"episode_0 has observations of shape \(3, 4\); it "
                                           r"needs \[T\+1, S\] with T = 3"):
        datasets.load(tmp_path / "main_data.hdf5")


def test_old_d4rl_file_without_next_observations(tmp_path):
    data = toy()
    fields = raw_fields(data)
    del fields["next_observations"]
    back = datasets.load(write_raw(tmp_path / "old.hdf5", **fields))
    # Row 9 (a time limit: its successor starts another episode) and the last row are dropped.
    keep = [i for i in range(12) if i not in (9, 11)]
    np.testing.assert_array_equal(back.observations, data.observations[keep])
    np.testing.assert_array_equal(back.next_observations, data.observations[[i + 1 for i in keep]])


def _bad(data: Dataset, **changes):
    fields = raw_fields(data)
    fields.update(changes)
    return {k: v for k, v in fields.items() if v is not None}


@pytest.mark.parametrize("name, make_fields, message", [
    ("missing", lambda d: _bad(d, actions=None), "missing key actions"),
    ("missing2", lambda d: _bad(d, actions=None, rewards=None), "missing keys actions, rewards"),
    ("short", lambda d: _bad(d, actions=d.actions[:-1]), "actions has shape [11, 2]; expected"),
    ("flat_obs", lambda d: _bad(d, observations=d.observations[:, 0]), "observations has shape"),
    ("next_obs", lambda d: _bad(d, next_observations=d.next_observations[:, :3]),
     "next_observations has shape [12, 3] but observations [12, 4]"),
    ("nan", lambda d: _bad(d, observations=np.where(np.arange(12)[:, None] == 7, np.nan,
                                                    d.observations)),
     "observations holds NaN or inf in float32, the precision training reads (1 rows, the "
     "first is row 7"),
    ("inf_reward", lambda d: _bad(d, rewards=np.full(12, np.inf, np.float32)),
     "rewards holds NaN or inf"),
    ("flags", lambda d: _bad(d, terminals=np.full(12, 2, np.int8)), "terminals must be 0 or 1"),
    ("strings", lambda d: _bad(d, rewards=np.array([b"x"] * 12)), "rewards must hold numbers"),
    ("other_env", lambda d: _bad(d, observations=np.zeros((12, 5), np.float32),
                                 next_observations=np.zeros((12, 5), np.float32)),
     "observation size 5 does not match env point_mass's 4"),
    ("other_actions", lambda d: _bad(d, actions=np.zeros((12, 3), np.float32)),
     "action size 3 does not match env point_mass's 2"),
    # Finite in float64, inf in the float32 that training reads.
    ("overflow", lambda d: _bad(d, observations=np.where(np.arange(12)[:, None] == 3, 1e300,
                                                         d.observations.astype(np.float64))),
     "observations holds NaN or inf in float32, the precision training reads (1 rows, the "
     "first is row 3"),
    ("out_of_bounds", lambda d: _bad(d, actions=np.where(np.arange(12)[:, None] == 5, 3.0,
                                                         d.actions)),
     "1 rows have actions outside env point_mass's bounds [-1, 1] (row 5 reaches 3)"),
])
def test_malformed_file_is_one_line_and_exit_2(name, make_fields, message, tmp_path, capsys):
    path = write_raw(tmp_path / f"{name}.hdf5", **make_fields(toy()))
    assert cli.main(["--offline", path, "--algo", "td3-bc"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("train.py: error: "), err
    assert message in err, err


def test_a_forged_size_is_refused_before_it_is_allocated(tmp_path, capsys):
    """A 3 KB file whose header declares 2e9 rows (30 GiB): refused from the header, with
    nothing read (an allocation of that size would fail or swap)."""
    path = tmp_path / "forged.hdf5"
    with h5py.File(path, "w") as f:
        for name, width in (("observations", 4), ("actions", 2), ("next_observations", 4),
                            ("rewards", 0), ("terminals", 0)):
            f.create_dataset(name, shape=(2_000_000_000, width) if width else (2_000_000_000,),
                             dtype="float32")
        f.attrs["env"] = "point_mass"
    assert path.stat().st_size < 10_000
    assert cli.main(["--offline", str(path), "--algo", "td3-bc"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "declares 2000000000 rows" in err, err


@pytest.mark.parametrize("argv, message", [
    (["--offline", "{dir}/nope.hdf5"], "no such file or folder"),
    (["--offline", "{dir}/text.hdf5"], "not a readable HDF5 file"),
    (["--offline", "{dir}/empty.hdf5"], "not a readable HDF5 file"),  # 0 bytes
    (["--offline", "{dir}/rowless.hdf5"], "no transitions"),  # the layout, 0 rows
    (["--offline", "{dir}"], "not a Minari dataset"),
    (["--offline", "{dir}/ok.hdf5", "--algo", "cql"], "--algo: invalid choice: 'cql'"),
    # A flag the algorithm does not read is refused, naming the algorithms that read it.
    (["--offline", "{dir}/ok.hdf5", "--algo", "td3-bc", "--beta", "0.1"],
     "--beta is not read by td3-bc, so it would change nothing; it is read by gnc-bc"),
    (["--offline", "{dir}/ok.hdf5", "--sweep", "alpha=1,2"],
     "--alpha is not read by gnc-bc, so it would change nothing; it is read by td3-bc"),
    (["--offline", "{dir}/ok.hdf5", "--algo", "iql", "--beta", "0.1"],
     "--beta is not read by iql, so it would change nothing; it is read by gnc-bc"),
    (["--offline", "{dir}/ok.hdf5", "--algo", "iql", "--sweep", "phi=0.05,0.1"],
     "--phi is not read by iql, so it would change nothing; it is read by bcq"),
    (["--offline", "{dir}/ok.hdf5", "--algo", "bcq", "--expectile", "0.8"],
     "--expectile is not read by bcq, so it would change nothing; it is read by iql"),
    (["--offline", "{dir}/ok.hdf5", "--algo", "td3-bc", "--pr_gradient", "diag"],
     "--pr_gradient is not read by td3-bc, so it would change nothing; it is read by gnc-bc"),
    (["--offline", "{dir}/ok.hdf5", "--algo", "gnc-bc", "--vae_hidden_size", "64"],
     "--vae_hidden_size is not read by gnc-bc, so it would change nothing; it is read by bcq"),
    (["--offline", "{dir}/ok.hdf5", "--sweep", "beta=0,x"], "--sweep beta: not a number"),
    (["--offline", "{dir}/ok.hdf5", "--beta", "-1"], "--beta must be >= 0"),
    (["--offline", "{dir}/ok.hdf5", "--target_period", "2.5"], "an integer >= 1"),
    (["--offline", "{dir}/ok.hdf5", "--num_updates", "10", "--eval_every", "20"],
     "no evaluation would run"),
    (["--offline", "{dir}/ok.hdf5", "--env", "hopper"], "observation size 4 does not match"),
    (["--offline", "{dir}/ok.hdf5", "--env", "nope"], "unknown env 'nope'"),
    (["--offline", "{dir}/noenv.hdf5"], "does not name its env; pass --env"),
    (["--offline", "{dir}/ok.hdf5", "--bogus", "1"], "unrecognized arguments"),
])
def test_bad_command_line_is_one_line_and_exit_2(argv, message, tmp_path, capsys):
    datasets.save(tmp_path / "ok.hdf5", toy())
    noenv = toy()
    noenv.metadata = {}
    datasets.save(tmp_path / "noenv.hdf5", noenv)
    (tmp_path / "text.hdf5").write_text("not hdf5")
    (tmp_path / "empty.hdf5").write_bytes(b"")
    write_raw(tmp_path / "rowless.hdf5", **{k: v[:0] for k, v in raw_fields(toy()).items()})
    assert cli.main([a.format(dir=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("train.py: error: "), err
    assert message in err, err


@pytest.mark.parametrize("argv, message", [
    (["make", "--env", "point_mass", "--kind", "great"], "--kind 'great': choose from"),
    (["make", "--env", "point_mass", "--kind", "medium", "--num_envs", "0"],
     "--num_envs must be a positive integer"),
    (["make", "--env", "point_mass", "--kind", "random", "--seeds", "2"], "--sweep and --seeds"),
    (["make", "--kind", "random"], "the following arguments are required: --env"),
    (["make", "--env", "point_mass", "--kind", "random", "--medium_fraction", "0.5"],
     "--medium_fraction is read only for the medium kinds"),
    (["make", "--env", "point_mass", "--kind", "expert", "--medium_fraction", "0.5"],
     "--medium_fraction is read only for the medium kinds"),
    (["make", "--env", "point_mass", "--kind", "random", "--num_timesteps", "1000"],
     "trains no policy, so the online run's flags (--num_timesteps) would change nothing"),
    (["info", "nope.hdf5"], "no such file or folder"),
    (["shuffle"], "usage:"),
])
def test_datasets_command_bad_input(argv, message, capsys, tmp_path):
    assert datasets_main(argv + (["--out", str(tmp_path)] if argv[0] == "make" else [])) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


def test_collected_streams_are_contiguous_and_end_in_timeouts():
    """Time-major rows [T, n] become env-major episodes; a stream cut by the collection ends in
    a timeout, a real time limit too, and next_obs is the true next state within a stream."""
    env = make_env("point_mass")
    venv = VecEnv(env, 3, 4)  # a 4-step time limit
    act = lambda params, obs, key: jnp.zeros((obs.shape[0], 2))
    rows, first = jax.jit(lambda k: collect(venv, act, None, k, 6))(jax.random.PRNGKey(0))
    data = as_dataset(rows, 16, {})
    assert len(data) == 16
    # Stream ends (rows 5, 11, 15 = the cut) and the time limits (rows 3, 9, 15).
    assert np.flatnonzero(data.timeouts).tolist() == [3, 5, 9, 11, 15]
    assert not data.terminals.any()
    inside = [i for i in range(15) if not data.timeouts[i]]
    np.testing.assert_allclose(data.next_observations[inside], data.observations[
        [i + 1 for i in inside]], atol=1e-6)
    assert np.isfinite(first).all() and first.shape == (3,)


def test_choose_expert_is_the_best_epoch_and_beats_random():
    assert choose_expert(np.array([10.0, 80.0, 60.0]), 20.0) == 1  # not the final epoch
    with pytest.raises(ConfigError, match="not above the random return 20.00"):
        choose_expert(np.array([10.0, 15.0, 12.0]), 20.0)


def test_choose_medium():
    returns = [10, 20, 35, 60, 80, 90]
    # target 10 + (90 - 10) / 3 = 36.7: epoch 2 (35) is closer than epoch 3 (60)
    assert choose_medium(returns, 10.0, 90.0, 1 / 3) == 2
    assert choose_medium(returns, 10.0, 90.0, 0.6) == 3  # 58: the first crossing, 60
    assert choose_medium([5, 40, 26, 90], 0.0, 90.0, 0.3) == 1  # 26 is closer, but after 40


def test_replay_history_rebuilds_the_ring_at_an_epoch():
    from gnc_brax import replay
    capacity, n = 8, 2
    ring = replay.init(capacity, 1, 1)
    history = ReplayHistory(capacity, n)
    for step in range(7):  # 14 rows into a ring of 8: it wraps
        value = jnp.full((n,), float(step))
        tr = Transition(obs=value[:, None], action=value[:, None], reward=value,
                        next_obs=value[:, None], terminated=0 * value, truncated=0 * value)
        ring = replay.insert(ring, tr)
        if step in (2, 6):
            history.add(ring, (step + 1) * n)
    np.testing.assert_array_equal(history.at(6).reward, [[0, 0], [1, 1], [2, 2]])
    np.testing.assert_array_equal(history.at(14).reward[:, 0], [3, 4, 5, 6])
    with pytest.raises(ConfigError, match="raise --buffer_size"):
        ReplayHistory(4, 2).add(ring, 14)


@pytest.mark.slow  # trains SAC (about a minute on a CPU)
def test_make_writes_every_kind(tmp_path):
    argv = ["make", "--env", "point_mass", "--kind", "all", "--size", "2000",
            "--collect_envs", "16", "--out", str(tmp_path), "--num_timesteps", "6400",
            "--num_evals", "6"]
    assert datasets_main(argv) == 0
    assert not list(tmp_path.glob(".*lock")), "a finished make leaves no lock behind"
    for kind in datasets.KINDS:
        data = datasets.load(tmp_path / f"point_mass-{kind}.hdf5", obs_size=4, action_size=2)
        meta = data.metadata
        assert meta["kind"] == kind and meta["env"] == "point_mass"
        assert meta["ref_expert_return"] > meta["ref_random_return"]
        if kind != "medium-replay":  # the replay buffer has its own size
            assert len(data) == (4000 if kind == "medium-expert" else 2000), kind
        # The record that remakes it: the command, the online run's settings, the versions.
        assert meta["command"] == "python -m gnc_brax.datasets make " + " ".join(argv[1:])
        assert meta["train_config"]["num_timesteps"] == 6400 and meta["seed"] == 0
        assert meta["versions"]["jax"] and meta["device"]["platform"] == "cpu"
        assert meta["sha256"] == datasets.checksum(data)
    # The recorded command, run again (here writing Minari's layout), makes the same data on
    # the same machine.
    again = tmp_path / "again"
    assert datasets_main([str(again) if a == str(tmp_path) else a for a in argv]
                         + ["--format", "minari"]) == 0
    for kind in datasets.KINDS:
        first = datasets.load(tmp_path / f"point_mass-{kind}.hdf5").metadata["sha256"]
        assert datasets.load(again / f"point_mass-{kind}").metadata["sha256"] == first, kind


def test_collected_episodes_start_from_fresh_states():
    """Every episode of the collection starts from a newly drawn state, not the env's first."""
    venv = VecEnv(make_env("point_mass"), 3, 4)
    act = lambda params, obs, key: jnp.zeros((obs.shape[0], 2))
    rows, _ = jax.jit(lambda k: collect(venv, act, None, k, 24))(jax.random.PRNGKey(0))
    starts = np.asarray(rows.obs)[::4].reshape(-1, 4)  # each env's obs at episode steps 0
    assert starts.shape == (18, 4) and np.all(starts[:, 2:] == 0)  # at rest: start states
    assert len({tuple(s) for s in starts.round(6)}) == 18
