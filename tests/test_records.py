"""Issue 40 part 2: every file we read back goes through one schema (gnc_brax/records/schemas.py),
and whatever JSON a user or a tool puts in any field is a result or one ConfigError naming the
file and the field, never another exception. No training here: the readers alone."""
import dataclasses
import json
import re
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from gnc_brax.config import TrainConfig, default_hyper
from gnc_brax.errors import ConfigError
from gnc_brax.records import schemas, runlog

ROOT = Path(__file__).resolve().parent.parent

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-2**40, 2**40) | st.floats() | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner,
                                                                  max_size=3),
    max_leaves=6)


def _sweep_root() -> dict:
    return {"config": dataclasses.asdict(TrainConfig(env="point_mass")),
            "hyper": default_hyper("gnc"), "given": {"eval_env": "my_env"},
            "run": {"checkpoint": {"every": None, "interval_s": 600.0, "keep": 2},
                    "loggers": ["tensorboard"]},
            "sweep": {"axes": [{"name": "beta", "values": [0.0, 0.05]}], "seeds": 2,
                      "runs": ["beta=0_seed=0"], "runs_per_batch": 4, "devices": 1},
            "sweep_run": {"seed": 0, "swept": {"beta": 0.0}}, "code": {"dirty": False}}


def _offline() -> dict:
    from gnc_brax.offline_config import OfflineConfig
    return {"config": dataclasses.asdict(OfflineConfig(env="point_mass")), "offline": True,
            "hyper": {"beta": 0.1}, "dataset": {"path": "d.hdf5", "transitions": 10,
                                                "sha256": "ab", "obs_size": 4,
                                                "action_size": 2, "metadata": {"env": "x"},
                                                "ref_random_return": 0.0,
                                                "ref_expert_return": 1.0}}


METRICS = {"epoch": 1, "env_steps": 96, "eval_return": 1.5, "eval_return_std": 0.1,
           "wall_s": 2.0, "sps": 40.0, "diverged": False, "critic_loss": 0.2}
STATUS = {"finished": False, "status": "diverged", "diverged": 1, "runs": 2, "wall_s": 3.0,
          "epoch": 2, "quantity": "critic loss"}
COMPARE = {"envs": ["point_mass"], "algos": ["gnc"], "sweep": ["beta=0,0.05"], "seeds": 5,
           "num_timesteps": 96, "flags": "--num_envs 4", "argv": ["x"]}


def _paths(doc, prefix=()):
    """Every field's path in ``doc`` (dicts and lists walked)."""
    out = [prefix] if prefix else []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(
        doc, list) else ()
    for key, value in items:
        out += _paths(value, prefix + (key,))
    return out


def _with(doc, path, value):
    doc = json.loads(json.dumps(doc))
    where = doc
    for key in path[:-1]:
        where = where[key]
    where[path[-1]] = value
    return doc


def _read_config(tmp_path, doc):
    path = tmp_path / "config.json"
    path.write_text(json.dumps(doc))
    return schemas.read_config(path)


def _read_metrics(tmp_path, doc):
    lines = [json.dumps(METRICS), json.dumps(doc), json.dumps({**METRICS, "epoch": 2})]
    first, middle, last = schemas.parse_metrics("\n".join(lines), "metrics.jsonl")
    return middle


def _read(schema):
    def read(tmp_path, doc):
        path = tmp_path / "f.json"
        path.write_text(json.dumps(doc))
        return schemas.read_file(path, schema)
    return read


def _read_attrs(tmp_path, doc):
    return schemas.check(schemas.DatasetAttrs, doc, "dataset d.hdf5: attribute")


READERS = {  # name: (a valid document, its reader)
    "config.json (a sweep member)": (_sweep_root(), _read_config),
    "config.json (offline)": (_offline(), _read_config),
    "metrics.jsonl": (METRICS, _read_metrics),
    "status.json": (STATUS, _read(schemas.StatusFile)),
    "compare.json": (COMPARE, _read(schemas.CompareFile)),
    "wandb_run.json": ({"id": "abc", "epoch": 3}, _read(schemas.WandbState)),
    "dataset attributes": ({"env": "hopper", "ref_random_return": -1.0,
                            "ref_expert_return": 10.0, "kind": "random", "size": 4},
                           _read_attrs),
}
ANY = settings(max_examples=150, deadline=None,
               suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.mark.parametrize("name", READERS)
def test_a_valid_file_reads_back_as_written(name, tmp_path):
    doc, read = READERS[name]
    assert read(tmp_path, doc) == json.loads(json.dumps(doc))


@pytest.mark.parametrize("name", READERS)
@ANY
@given(data=st.data())
def test_any_json_in_any_field_is_a_result_or_one_config_error(name, tmp_path, data):
    doc, read = READERS[name]
    path = data.draw(st.sampled_from(_paths(doc)))
    edited = _with(doc, path, data.draw(JSON))
    try:
        assert isinstance(read(tmp_path, edited), dict)
    except ConfigError as e:
        assert "\n" not in str(e)
        assert "field " in str(e) or "not a JSON object" in str(e), e


@pytest.mark.parametrize("name", READERS)
@ANY
@given(doc=JSON)
def test_any_json_as_the_whole_file_is_a_result_or_one_config_error(name, tmp_path, doc):
    try:
        read = READERS[name][1]
        assert isinstance(read(tmp_path, doc), dict)
    except ConfigError as e:
        assert "\n" not in str(e)


@pytest.mark.parametrize("path, value, says", [
    (("config", "num_envs"), "16", "field config.num_envs: input should be a valid integer"),
    (("config", "num_envs"), 16.0, "field config.num_envs: input should be a valid integer"),
    (("config", "num_envs"), 0, "field config.num_envs: --num_envs must be a positive integer"),
    (("config", "algo"), "gnc2", "field config.algo: --algo must be one of"),
    (("config", "normalize_obs"), 0, "field config.normalize_obs: input should be a valid "
     "boolean"),
    (("config", "seed"), -1, "field config.seed"),
    (("config", "no_such_flag"), 1, "field config.no_such_flag: no such setting"),
    (("hyper", "beta"), float("inf"), "field hyper.beta: must be a finite number"),
    (("given",), "xyz", "field given: input should be a valid dictionary"),
    (("run",), [], "field run: input should be a valid dictionary"),
    (("run", "checkpoint", "keep"), 0, "field run.checkpoint.keep: input should be greater"),
    (("sweep", "axes", 0, "values"), [], "field sweep.axes.0.values"),
    (("sweep", "seeds"), "2", "field sweep.seeds"),
    (("sweep_run", "seed"), -3, "field sweep_run.seed"),
])
def test_each_wrong_field_is_named(tmp_path, path, value, says):
    """The checks themselves: a type, a range or a name the schema must refuse (the property
    tests above would pass on a reader that accepts everything)."""
    with pytest.raises(ConfigError, match=re.escape(says)):
        _read_config(tmp_path, _with(_sweep_root(), path, value))


@pytest.mark.parametrize("line, says", [
    ("{}", "line 2: field epoch: field required"), ('{"epoch": null}', "line 2: field epoch"),
    ('{"epoch": "x"}', "line 2: field epoch"), ('{"epoch": 0}', "line 2: field epoch"),
    ("42", "line 2: not a JSON object"), ("[1, 2]", "line 2: not a JSON object"),
    ('{"epoch": 2, "eval_return": "x"}', "line 2: field eval_return"),
    ('{"epoch": 2, "critic_loss": [1]}', "line 2: field critic_loss"),
    ('{"epoch": 2, "pbt_exploit": "x"}', "line 2: field pbt_exploit"),  # issue 54
    ('{"epoch": 2, "grad_steps": 1.5}', "line 2: field grad_steps"),
])
def test_a_bad_metrics_line_is_named_by_its_number(line, says):
    text = "\n".join([json.dumps(METRICS), line, json.dumps({**METRICS, "epoch": 3})])
    with pytest.raises(ConfigError, match=re.escape(f"metrics.jsonl: {says}")):
        schemas.parse_metrics(text, "metrics.jsonl")


@pytest.mark.parametrize("status, says", [
    ({"finished": False, "status": "diverged", "epoch": "2"}, "field epoch"),  # issue 54
    ({"finished": False, "status": "stoped"}, "field status"),
    ({"finished": False, "status": "diverged", "epoch": 2, "env_step": -1}, "field env_step"),
])
def test_a_damaged_status_file_is_named(tmp_path, status, says):
    (tmp_path / "status.json").write_text(json.dumps(status))
    with pytest.raises(ConfigError, match=re.escape(says)):
        schemas.read_file(tmp_path / "status.json", schemas.StatusFile)


def test_a_count_edited_backwards_is_refused_on_resume(tmp_path):
    from gnc_brax.records import runlog
    from gnc_brax.run.driver import kept_metrics
    lines = [{"epoch": e, "env_steps": 100 * e} for e in (1, 2, 3)]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
    assert len(kept_metrics(tmp_path, 3)) == 3
    lines[1]["env_steps"] = 500
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(m) + "\n" for m in lines))
    with pytest.raises(ConfigError, match="env_steps go back from one epoch to the next"):
        kept_metrics(tmp_path, 3)
    assert runlog.METRICS == "metrics.jsonl"


def test_a_torn_last_metrics_line_is_left_out():
    text = json.dumps(METRICS) + '\n{"epoch": 2, "eval_ret'
    assert schemas.parse_metrics(text, "m") == [METRICS]


@pytest.mark.parametrize("attrs, says", [
    ({"env": 5}, "field env: input should be a valid string"),
    ({"env": ["hopper"]}, "field env"), ({"ref_random_return": "x"}, "field ref_random_return"),
    ({"ref_expert_return": float("nan")}, "field ref_expert_return: must be a finite number"),
])
def test_a_dataset_attribute_of_the_wrong_type_is_named(attrs, says):
    with pytest.raises(ConfigError, match=re.escape(says)):
        schemas.check(schemas.DatasetAttrs, attrs, "dataset d.hdf5: attribute")
    assert schemas.check(schemas.DatasetAttrs, {"env": ""}, "d") == {"env": None}  # HDF5's None


# The json.load calls outside records/schemas.py, each a file that is not one of a run folder's kinds.
NOT_A_RECORD = {
    "gnc_brax/records/compile_times.py": "the compile-time table in the XLA cache folder",
    "gnc_brax/records/checkpoint.py": "a JSON round trip of the identity, no file",
    "gnc_brax/records/members.py": "a JSON round trip of a value, no file",
    "gnc_brax/records/datasets.py": "the JSON of an HDF5 attribute save wrote: checked as the "
                                     "dataset's attributes right after",
    "gnc_brax/records/minari.py": "Minari's metadata.json and env_spec: checked as the "
                                   "dataset's attributes right after",
}


def test_no_other_code_reads_the_files_records_reads():
    found = {}
    for path in sorted((ROOT / "gnc_brax").rglob("*.py")) + [ROOT / "train.py"]:
        rel = str(path.relative_to(ROOT))
        if rel != "gnc_brax/records/schemas.py" and re.search(r"json\.loads?\(", path.read_text()):
            found[rel] = True
    assert set(found) == set(NOT_A_RECORD), sorted(found)
    assert not hasattr(runlog, "read_json")  # the unchecked reader is gone


COMPARE_ARGV = ["--envs", "drift", "--algos", "gnc", "--seeds", "1", "--num_timesteps",
                "400", "--flags", "--num_envs 4 --num_evals 2"]


@pytest.mark.parametrize("text, flags, says", [
    ("{not json", None, "compare.json: not JSON"),
    ("[1, 2]", None, "compare.json: not a JSON object"),
    ('{"seeds": "5"}', None, "compare.json: field seeds: input should be a valid integer"),
    (None, "--num_envs '8", "--flags \"--num_envs '8\": no closing quotation"),
])
def test_a_comparison_s_damaged_file_or_flags_are_one_line(tmp_path, capsys, text, flags, says):
    """Before any cell runs (these end before anything compiles)."""
    from gnc_brax import compare
    if text is not None:  # a comparison's folder (its manifest names compare.json), edited
        from gnc_brax.records import manifest
        manifest.start(tmp_path)
        manifest.enter(tmp_path, "compare.json")
        (tmp_path / "compare.json").write_text(text)
    argv = COMPARE_ARGV[:-1] + [flags or COMPARE_ARGV[-1], "--out", str(tmp_path)]
    assert compare.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err, err


@pytest.mark.parametrize("env", [5, [1, 2]])
def test_a_dataset_whose_env_attribute_is_not_a_name_is_one_line(tmp_path, env):
    """The adversarial pass's case, through the loader (HDF5 attributes as h5py reads them)."""
    import h5py
    import numpy as np
    from gnc_brax.records import datasets
    n = 8
    data = datasets.Dataset(
        observations=np.zeros((n, 4), np.float32), actions=np.zeros((n, 2), np.float32),
        rewards=np.zeros(n, np.float32), next_observations=np.zeros((n, 4), np.float32),
        terminals=np.zeros(n, bool), timeouts=np.zeros(n, bool), metadata={"env": "point_mass"})
    path = datasets.save(tmp_path / "d.hdf5", data)
    with h5py.File(path, "a") as f:
        f.attrs["env"] = np.asarray(env) if isinstance(env, list) else env
    with pytest.raises(datasets.DatasetError, match=r"d\.hdf5: attribute: field env: input "
                                                     r"should be a valid string"):
        datasets.load(path)
