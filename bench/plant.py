"""TESTING.md's planted bugs, rerun: each bug planted in a scratch worktree of HEAD (never in
this checkout, whose runs may be importing it), its tests run there with this checkout's venv,
then the file restored.

    python bench/plant.py mechanism [INDEX...]   # the mechanism metrics and their reports
    python bench/plant.py offline [INDEX...]     # the offline datasets' records and table
    python bench/plant.py warp [INDEX...]        # MuJoCo Warp (--impl warp)
    python bench/plant.py layout [INDEX...]      # the layers' import test (issue 53)
    python bench/plant.py request [INDEX...]     # the API's typed request (issue 53 part 1)
    python bench/plant.py folder_code [INDEX...] # no code run from a run folder (issue 54)
    python bench/plant.py user_files [INDEX...]  # no user file replaced (issue 54)
    python bench/plant.py no_op_flags [INDEX...] # flags that change nothing, refused (issue 54)

Prints the failing tests of each plant; a plant whose tests all pass is a test that cannot see it.
"""
import pathlib
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent.parent
PYTHON = sys.executable
MECHANISM = [
 ("no termination mask in the value episodes", "gnc_brax/mechanism.py",
  "            alive = alive * (1.0 - (s.done > 0))\n", "            alive = alive\n",
  "tests/test_mechanism.py -k overestimation_matches"),
 ("the first action's entropy bonus kept", "gnc_brax/mechanism.py",
  "    returns = (y_sum + first_bonus) / count", "    returns = y_sum / count",
  "tests/test_mechanism.py -k overestimation_matches"),
 ("the discount applied after the scored state is added", "gnc_brax/mechanism.py",
  "            weight = gamma * weight\n            if scored:", "            if scored:",
  "tests/test_mechanism.py -k 'overestimation_matches or drift_scores'"),
 ("max for min over the critics (Critics.value, SAC family)", "gnc_brax/agents/sac.py",
  "        return jnp.min(nets.critic_apply(state[\"critic\"], obs, action), axis=0)",
  "        return jnp.max(nets.critic_apply(state[\"critic\"], obs, action), axis=0)",
  "tests/test_mechanism.py -k what_the_metrics"),
 ("TD3's actor critic the min, not the first", "gnc_brax/agents/td3.py",
  "        actor_q=lambda state, obs, action: nets.critic_apply_one(first_critic(state[\"critic\"]),\n                                                                 obs, action),",
  "        actor_q=lambda state, obs, action: jnp.min(nets.critic_apply(state[\"critic\"], obs, action), 0),",
  "tests/test_mechanism.py -k what_the_metrics"),
 ("the mean for the 95th percentile", "gnc_brax/mechanism.py",
  "jnp.percentile(norm, 95.0)", "jnp.mean(norm)", "tests/test_mechanism.py -k action_gradients"),
 ("the Frobenius norm for the spectral norm", "gnc_brax/mechanism.py",
  "    return jnp.sqrt(jnp.maximum(jnp.linalg.eigvalsh(gram)[..., -1], 0.0))",
  "    return jnp.sqrt(jnp.trace(gram, axis1=-2, axis2=-1))", "tests/test_mechanism.py -k lipschitz"),
 ("the action change counted after an episode ended", "gnc_brax/acting.py",
  "            moved = alive * (t > 0)", "            moved = 1.0 * (t > 0)",
  "tests/test_mechanism.py -k smoothness"),
 ("the regularizer's Q term of the first critic, not the lowest", "gnc_brax/agents/sac.py",
  "            q = jnp.take_along_axis(q, lowest[None], axis=0)[0]\n", "            q = q[0]\n",
  "tests/test_mechanism.py -k gnc_terms"),
 ("a seed scored by its last evaluation, not its run's mean", "gnc_brax/mechanism_report.py",
  "    return float(np.mean(values)) if values.size else math.nan",
  "    return float(values[-1]) if values.size else math.nan", "tests/test_reports.py -k mechanism_report_scores"),
 ("the mean for the IQM", "gnc_brax/cross_task.py",
  "np.array([metrics.aggregate_iqm(x)])", "np.array([metrics.aggregate_mean(x)])",
  "tests/test_reports.py -k normalizes"),
 ("a user's file of an output's name replaced (the check dropped)", "gnc_brax/run/manifest.py",
  "    theirs = [n for n in names_ if (folder / n).exists() and not names(folder, n)]",
  "    theirs = []", "tests/test_reports.py -k never_replaced"),
 ("the evaluation's metrics dropped from the records", "gnc_brax/loop.py",
  "            out.update(**extra, **self.value_episodes(",
  "            dict(**extra, **self.value_episodes(",
  "tests/test_mechanism.py -k every_online_agent"),
 ("the state's epoch counter turned float after the first epoch (a retrace)", "gnc_brax/loop.py",
  "        return state.replace(key=key, epochs=epochs), out",
  "        return state.replace(key=key, epochs=epochs * 1.0), out",
  "tests/test_mechanism.py -k compiles_once"),
 ("normalized by the best alone (random dropped)", "gnc_brax/cross_task.py",
  "                    \"rows\": {n: [(x - ref[\"random\"]) / scale for x in v]",
  "                    \"rows\": {n: [x / best for x in v]", "tests/test_reports.py -k normalizes"),
]
OFFLINE = [
 ("a dataset's record not checked on load", "gnc_brax/datasets/__init__.py",
  "    check_record(data, str(path))\n", "",
  "tests/test_offline_datasets.py -k changed_after"),
 ("no checksum in the record save writes", "gnc_brax/datasets/__init__.py",
  "    data.metadata.update(transitions=len(data), sha256=checksum(data))",
  "    data.metadata.update(transitions=len(data))",
  "tests/test_offline_datasets.py -k 'changed_after or info_json'"),
 ("the command left out of a made dataset's record", "gnc_brax/offline/collect.py",
  "episode_length=episode_length, seed=config.seed, command=command,",
  "episode_length=episode_length, seed=config.seed,",
  "tests/test_offline_datasets.py -m slow -k make_writes_every_kind"),
 ("held on either half of the claim (or for and)", "gnc_brax/offline_report.py",
  "\"held\" if p[\"return\"] == \"higher\" and p[\"spread\"] == \"tighter\"",
  "\"held\" if p[\"return\"] == \"higher\" or p[\"spread\"] == \"tighter\"",
  "tests/test_reports.py -k offline_report_scores"),
 ("the mean for the IQM across datasets", "gnc_brax/offline_report.py",
  "lambda x: np.array([metrics.aggregate_iqm(x)])", "lambda x: np.array([metrics.aggregate_mean(x)])",
  "tests/test_reports.py -k offline_report_scores"),
 ("a diverged seed not counted", "gnc_brax/offline_report.py",
  "sum(1 for s in status if s.get(\"status\") == \"diverged\")", "0",
  "tests/test_reports.py -k offline_report_scores"),
 ("scored by the raw return, not the normalized score", "gnc_brax/offline_report.py",
  "KEY = \"normalized_score\"", "KEY = \"eval_return\"",
  "tests/test_reports.py -k offline_report_scores"),
 ("GNC-BC's one cell not read for the other setting", "gnc_brax/offline_report.py",
  "SAME_IN_BOTH = (\"gnc-bc\",)", "SAME_IN_BOTH = ()",
  "tests/test_reports.py -k offline_report_scores"),
 ("Minari's episode observations without the final next state (the first of the next)",
  "gnc_brax/datasets/minari.py",
  "                                                    data.next_observations[b - 1:b]])",
  "                                                    data.observations[min(b, len(data) - 1):][:1]])",
  "tests/test_offline_datasets.py -k minari_layout_round_trips"),
 ("Minari's next-state check dropped (a dataset it can't hold written anyway)",
  "gnc_brax/datasets/minari.py",
  "    if not np.array_equal(data.next_observations[inside], data.observations[1:][inside[:-1]]):",
  "    if False:", "tests/test_offline_datasets.py -k minari_layout_refuses"),
 ("a NaN final evaluation scored as NaN (the cell's statistics lost), not its last finite one",
  "gnc_brax/offline_report.py", "    return {\"final\": [seed_score(m) for m in metrics],",
  "    return {\"final\": [float(run_score(m, KEY)) for m in metrics],",
  "tests/test_reports.py -k nan_final"),
 ("a user's offline.md replaced (outputs not claimed)", "gnc_brax/offline_report.py",
  "    manifest.claim_outputs(out, [\"offline.md\", \"offline.json\"] + pngs)\n", "",
  "tests/test_reports.py -k offline_report_refuses"),
]
WARP = [
 ("Warp's model put from the XML's options, not the env's (Brax's ant and humanoid)", "envs/warp.py",
  "WarpPhysics.build(with_options_of(env.sys), worlds", "WarpPhysics.build(env.sys.mj_model, worlds",
  "tests/test_warp.py -k solver_options"),
 ("the action dropped from Warp's step (ctrl not set)", "envs/warp.py",
  "self.fill(data).replace(ctrl=ctrl)", "self.fill(data)",
  "tests/test_warp.py -k follows_jax_from"),
 ("the overflow bits masked away", "envs/warp.py",
  "CAPACITY_MASK = sum(_CAPACITY_BITS)", "CAPACITY_MASK = 0",
  "tests/test_warp.py -k 'too_small or outgrows'"),
 ("the host loop's overflow stop dropped", "gnc_brax/run/host_loop.py",
  "        if overflow:\n            self.driver.overflowed(", "        if False:\n            self.driver.overflowed(",
  "tests/test_warp.py -k outgrows"),
 ("the evaluation's overflow not reported", "gnc_brax/acting.py",
  "    if report_overflow:  #", "    if False:  #", "tests/test_warp.py -k too_small"),
 ("auto choosing warp on a CPU", "gnc_brax/config.py",
  'jax.default_backend() == "gpu" and impl_available', "impl_available",
  "tests/test_warp.py -k auto_is_jax"),
 ("--impl warp accepted for a closed-form env", "gnc_brax/config.py",
  "    if not spec.mjx:\n        raise ConfigError(f\"--impl warp: {config.env}",
  "    if False:\n        raise ConfigError(f\"--impl warp: {config.env}",
  "tests/test_warp.py -k cannot_run"),
 ("a model field Warp keeps once randomized per env", "envs/warp.py",
  "        if name in batchable and not batchable[name]:", "        if False:",
  "tests/test_warp.py -k randomizing"),
 ("a sweep's trainer not resized for its runs", "gnc_brax/loop.py",
  'return self if self.impl == "jax" or runs <= self.runs else self.remake(runs=runs)',
  "return self", "tests/test_warp.py -k learns_compiles"),
 ("the contact buffer sized without the start slots' reset", "gnc_brax/loop.py",
  "config.num_envs * (1 + START_SLOTS)", "config.num_envs",
  "tests/test_warp.py -k learns_compiles"),
 ("a folder from before --impl resumed on auto's choice", "gnc_brax/run/resumed.py",
  'TrainConfig(**{"impl": "jax", **info["config"]})', 'TrainConfig(**info["config"])',
  "tests/test_warp.py -k before_impl"),
 ("impl jax kept in the checkpoint's identity", "gnc_brax/run/runlog.py",
  '                       and not (k == "impl" and v == "jax")}', "                       }",
  "tests/test_warp.py -k before_impl"),
 ("replay rows gathered through the one-shard block view (a buffer copy per env step)",
  "gnc_brax/replay.py", "    if shards == 1:\n        return jnp.take(buf, idx[0], axis=0)[None]",
  "    if False:\n        return jnp.take(buf, idx[0], axis=0)[None]",
  "tests/test_replay.py -k in_place"),
 ("Warp's programs run while others still compile (the main job's crash on a GPU)",
  "gnc_brax/run/runner.py", '            if self.trainer.impl == "warp":\n', "            if False:\n",
  "tests/test_warp.py -k runs_nothing"),
 ("the action dropped from Warp's step, seen by the test of every listed env", "envs/warp.py",
  "self.fill(data).replace(ctrl=ctrl)", "self.fill(data)",
  "tests/test_warp.py -k 'every_listed and (hopper or ant or halfcheetah)'"),
]
LAYOUT = [
 ("a record imports the console (runfolder -> console, issue 53)", "gnc_brax/run/runfolder.py",
  "from gnc_brax.run import distributed, manifest\n",
  "from gnc_brax.run import console, distributed, manifest\n",
  "tests/test_layout.py -k back_up"),
 ("the offline trainer (the compiled loop) imports the datasets module (records)",
  "gnc_brax/offline/trainer.py", "from gnc_brax.types import Dataset, Transition\n",
  "from gnc_brax.datasets import Dataset\nfrom gnc_brax.types import Transition\n",
  "tests/test_layout.py -k back_up"),
 ("make_datasets with its record inlined again (85 lines)", "gnc_brax/offline/collect.py",
  "    base = base_record(config, hyper, episode_length, collect_envs, medium_fraction, command)\n",
  "    base = base_record(config, hyper, episode_length, collect_envs, medium_fraction, command)\n"
  + "    pass\n" * 5, "tests/test_layout.py -k 80_lines"),
 ("a function of the compiled loop imports a run kind", "gnc_brax/loop.py",
  "    def epoch(self, state: TrainingState):\n",
  "    def epoch(self, state: TrainingState):\n        from gnc_brax.run import runner  # noqa\n",
  "tests/test_layout.py"),
 ("an import kept in a function without its reason", "gnc_brax/__init__.py",
  "        from gnc_brax import export  # lazy: jax\n", "        from gnc_brax import export\n",
  "tests/test_layout.py -k says_why"),
 ("a sweep's budget raised on --resume (the rule dropped from run/resumed.py)",
  "gnc_brax/run/resumed.py",
  "    if num_timesteps is not None:\n        raise ConfigError(\"a sweep's budget",
  "    if False:\n        raise ConfigError(\"a sweep's budget",
  "tests/test_sweep.py -k own_request"),
 ("a single run's resume of a sweep's folder let through", "gnc_brax/api.py",
  '        for kind in ("sweep", "offline")})', '        for kind in ()})',
  "tests/test_sweep.py -k own_request"),
]
REQUEST = [
 ("a string taken for a bool (bool('false') is True)", "gnc_brax/request.py",
  "        if is_bool(value):\n            return bool(value)",
  "        if is_bool(value) or isinstance(value, str):\n            return bool(value)",
  "tests/test_request.py"),
 ("Brax's learning_rate sets the actor's only", "gnc_brax/request.py",
  '"learning_rate": ("lr_actor", "lr_critic")', '"learning_rate": ("lr_actor",)',
  "tests/test_request.py -k cli_parse"),
 ("the request parsed from a command line again", "gnc_brax/request.py",
  "    args = parser.parse_args([])", '    args = parser.parse_args(["--env", env])',
  "tests/test_request.py -k command_line"),
 ("a folder that is not a path let through", "gnc_brax/api.py",
  "    for name, folder in folders.items():", "    for name, folder in ():",
  "tests/test_request.py -k not_a_path"),
 ("a swept list dropped from the API's sweep", "gnc_brax/api.py",
  "**fixed), swept=swept, pbt=pbt)", "**fixed), swept={}, pbt=pbt)",
  "tests/test_api.py -k sweep_returns_every_member"),
]
FOLDER_CODE = [
 ("a factory a run folder names imported unnamed", "envs/registry.py",
  "        if name not in NAMED:\n", "        if False:\n",
  "tests/test_run_folder_code.py -k never_called"),
 ("--eval --env of another env let through", "gnc_brax/inspection/run.py",
  '    if env is not None and named(env) != values.get("env"):',
  '    if env is not None and named(env) is None:', "tests/test_run_folder_code.py -k named_again"),
 ("--resume --env of another env let through", "gnc_brax/run/resumed.py",
  "    if env is not None and env != trained:",
  "    if env is None and env != trained:", "tests/test_run_folder_code.py -k named_again"),
 ("--resume --env not naming the factory", "gnc_brax/cli.py",
  "        given = run_flags(args, besides=(\"num_timesteps\", \"env\"))\n        named(args.env)",
  "        given = run_flags(args, besides=(\"num_timesteps\", \"env\"))", "tests/test_run_folder_code.py -k named_again"),
 ("the API's string env not named", "gnc_brax/api.py",
  "        return registry.named(environment), None", "        return environment, None",
  "tests/test_run_folder_code.py -k load_policy"),
]
USER_FILES = [
 ("a checkpoint not sealed once written (a user's file inside it deleted by rotation and "
  "--overwrite)", "gnc_brax/run/checkpoint.py",
  "            manifest.seal(self.run_dir / FOLDER, str(epoch))\n", "            pass\n",
  "tests/test_run_safety.py -k user_file_in_a_checkpoint"),
 ("a rotated checkpoint deleted whatever it holds", "gnc_brax/run/checkpoint.py",
  "            if theirs or not manifest.names(folder, str(step)):",
  "            if not manifest.names(folder, str(step)):",
  "tests/test_run_safety.py -k user_file_in_a_checkpoint"),
 ("a sealed tree's extra files not foreign (--overwrite deletes them)", "gnc_brax/run/manifest.py",
  "            out += [f\"{prefix}{name}/{f}\" for f in foreign_in_tree(folder, name)]",
  "            out += []", "tests/test_run_safety.py -k user_file_in_a_checkpoint"),
 ("a resume's check of the names it writes dropped", "gnc_brax/run/runfolder.py",
  "            if not fresh and manifest.kept(out):\n                check_resumable(out)",
  "            if False:\n                check_resumable(out)",
  "tests/test_run_safety.py -k never_replaces_a_user_file"),
 ("members' files left out of that check (the root's alone)", "gnc_brax/run/runfolder.py",
  "    theirs = [f for f in foreign_entries(out) if WRITTEN.fullmatch(f.rstrip(\"/\").split(\"/\")[-1])]",
  "    theirs = [f for f in foreign_entries(out) if \"/\" not in f and WRITTEN.fullmatch(f)]",
  "tests/test_run_safety.py -k never_replaces_a_user_file"),
 ("plot's check of the file it replaces dropped", "gnc_brax/plot.py",
  "        check_replaceable(out, given=args.out is not None)\n", "",
  "tests/test_inspect.py -k never_replaces"),
 ("plot's default in a folder of no manifest replaced", "gnc_brax/plot.py",
  "    if manifest.kept(out.parent) or not given:", "    if manifest.kept(out.parent):",
  "tests/test_inspect.py -k never_replaces"),
]
NO_OP_FLAGS = [
 ("--list_envs beside training flags let through", "gnc_brax/cli.py",
  "        if given or args.resume is not None:\n", "        if False:\n",
  "tests/test_accepted_but_wrong.py -k change_nothing"),
 ("--runs_per_batch above the sweep's runs let through", "gnc_brax/cli.py",
  "args.runs_per_batch > runs:", "args.runs_per_batch > 10 ** 9:",
  "tests/test_accepted_but_wrong.py -k change_nothing"),
 ("--pbt with one evaluation told to give fewer than 1", "gnc_brax/pbt.py",
  "fix = (f\"give fewer than {num_evals}\" if num_evals > 1 else", "fix = (f\"give fewer than {num_evals}\" if True else",
  "tests/test_accepted_but_wrong.py -k change_nothing"),
 ("--resume --num_timesteps of the run's own epochs let through", "gnc_brax/run/resumed.py",
  "        if evals == config.num_evals:  #", "        if False:  #",
  "tests/test_accepted_but_wrong.py -k own_budget"),
 ("--eval of a sweep's folder: 'has no params.msgpack'", "gnc_brax/inspection/run.py",
  "    if members:\n", "    if False:\n", "tests/test_accepted_but_wrong.py -k names_its_runs"),
]
GROUPS = {"mechanism": MECHANISM, "offline": OFFLINE, "warp": WARP, "layout": LAYOUT,
          "request": REQUEST, "folder_code": FOLDER_CODE, "user_files": USER_FILES,
          "no_op_flags": NO_OP_FLAGS}

if len(sys.argv) < 2 or sys.argv[1] not in GROUPS:
    sys.exit(f"usage: python bench/plant.py {{{'|'.join(GROUPS)}}} [INDEX...]")
plants, only = GROUPS[sys.argv[1]], sys.argv[2:]
ROOT = pathlib.Path(tempfile.mkdtemp(prefix="gnc_brax_plants_")) / "tree"
subprocess.run(["git", "-C", str(HERE), "worktree", "add", "-q", "--detach", str(ROOT), "HEAD"],
               check=True)
for i, (what, path, old, new, tests) in enumerate(plants):
    if only and str(i) not in only:
        continue
    f = ROOT / path
    text = f.read_text()
    assert text.count(old) == 1, (what, text.count(old))
    f.write_text(text.replace(old, new))
    try:
        r = subprocess.run(f"cd {ROOT} && GNC_BRAX_SLOW=1 {PYTHON} -m pytest -q -p no:cacheprovider -n 0 {tests} 2>&1 | grep -E '^(FAILED|ERROR)|passed|failed'",
                           shell=True, capture_output=True, text=True)
        print(f"[{i}] {what}:\n{r.stdout}", flush=True)
    finally:
        f.write_text(text)
subprocess.run(["git", "-C", str(HERE), "worktree", "remove", "--force", str(ROOT)], check=True)
