"""OPPO against its baselines on the same data: one resumable harness, one results file.

    python benchmarks/harness.py run --datasets hopper-medium,hopper-medium-replay \
        --methods oppo,oppo-a,iql+r,iql+rpsi,dt+r,bc --seeds 0,1,2 --steps 5000 --jobs 2
    python benchmarks/harness.py run --datasets hopper-medium --methods oppo \
        --labels 500,1000,50000                                  # claim (d)
    python benchmarks/harness.py run --datasets hopper-medium --methods oppo \
        --variant z_dim=8 --variant alpha=0.1                    # appendix vs public code
    python benchmarks/harness.py run --datasets hopper-medium-replay --methods oppo \
        --steps 30000 --checkpoint-every 1000 --track-best        # long: resumes if stopped
    python benchmarks/harness.py run --datasets hopper-medium --methods oppo \
        --labels 50000 --horizon 200                               # the public code's teacher
    python benchmarks/harness.py run --datasets oppo-sb/lift/mixed-v0 --methods oppo,bc \
        --steps 30000 --checkpoint-every 1000                     # manipulation: success rate
    python benchmarks/harness.py table                           # rewrites RESULTS.md
    python benchmarks/harness.py deploy          # older OPPO runs: the deployment variants

Every method sees the same dataset, the same scripted labels (by seed and count), the same
number of gradient steps and the same 10 evaluation episodes (env seeds 1000..1009) with its
final policy; on this project's robosuite tasks 50 episodes (seeds 1000..1049), whose success
rate the table reports, d3rlpy's policy exported as TorchScript and scored here, since its
environment cannot make those envs (DT, which acts through d3rlpy's stateful wrapper, is not
run there). Each finished run appends one JSON line to benchmarks/results.jsonl; a rerun
skips what is already there, and a run stopped midway (OPPO's or a d3rlpy baseline's)
resumes from its last checkpoint (``--checkpoint-every``, bit-exact). Rows carry their
dataset's episode and step counts and mean return (``data``), and a run on another build of
a dataset (a rebuild from the same recipe on another machine gave other data) is refused
rather than mixed into its table. OPPO runs
add rows for the policy conditioned on the embedding of the best and the worst dataset
segment (``oppo@z_high``, ``oppo@z_low``) and whole trajectory (``oppo@z_high_traj``,
``oppo@z_low_traj``, the paper's definition) and, for seed 0 without a variant, the z-space
percentile (``zspace``);
every OPPO row carries ``context_use``, the policy's action error with each window's own
embedding, another window's of the same episode, a shuffled window's and z* (``deploy`` adds
a ``context`` row with the same-episode figure to runs made before it), and every OPPO run
adds rows for its policy deployed
with z* rescaled to the dataset embeddings' norm and with the embedding nearest to z*
(``oppo@z*-rescaled``, ``oppo@z-nearest``). OPPO, OPPO-a and IQL+r_psi runs add a ``prefs``
row: how their learned preferences (distance to z*, or the reward model's return) order 1000
fresh scripted pairs no run trains on. d3rlpy (IQL, DT, BC) runs in its own environment
(.venv-d3rlpy, see benchmarks/minari_consumers.sh) through benchmarks/d3rlpy_baselines.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import itertools
import json
import os
import platform
import shlex
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # its siblings (tables, ray_grid) import by name, as scripts do
    sys.path.insert(0, str(HERE))
ROOT = HERE.parent
MAIN_RESULTS = HERE / "results.jsonl"
RUNS = HERE / "runs"
FIGURES = HERE / "figures"
D3RLPY_PYTHON = ROOT / ".venv-d3rlpy" / "bin" / "python"
METHODS = ("oppo", "oppo-a", "iql+r", "iql+rpsi", "dt+r", "bc")
EVAL_EPISODES = 10
ROBOT_EVAL_EPISODES = 50
"""Final-policy episodes on this project's own envs (``oppo_sb/Lift-v0``, ...): a success
rate needs more than 10 (the MuJoCo tasks' D4RL convention)."""
EVAL_SEED = 1000
REWARD_MODEL_STEPS = 2000
TEST_PAIRS, TEST_LABEL_SEED = 1000, 10_000
"""Fresh scripted pairs that no run trains on (one set per dataset, segment length and
teacher horizon), on which OPPO's z* and IQL+r_psi's reward model are both scored."""
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    # Same shape as the paper's model at a quarter of its width and two thirds of its depth:
    # about 8x cheaper per step, so 3 seeds x 6 methods fit in hours on 2 CPU cores.
    "cpu": {"embed_dim": 64, "n_layer": 2},
}
"""Overrides of the dataset's benchmarks/configs/<dataset>.yaml (the paper's values)."""


# ------------------------------------------------------------------------------ run specs
SEGMENT_LEN = 20
"""Preference segment length unless --segment-len says otherwise (rows without the field
were labelled with it)."""


def data_stamp(dataset: str) -> tuple[dict[str, Any], str]:
    """What tells one build of a dataset from another, and the id of its env. A rebuild
    from the same recipe on another machine gave other data, sometimes with the same episode
    and step counts (a halfcheetah episode always lasts 1000 steps), hence the mean return."""
    import numpy as np

    from oppo_sb.errors import OPPOError
    from oppo_sb.minari_io import load_minari

    try:
        data = load_minari(dataset)
    except OPPOError as exc:  # unknown id or alias, not built: one line, not a traceback
        raise SystemExit(str(exc)) from None
    returns = [float(np.sum(e.rewards)) for e in data.iterate_episodes()]
    return ({"episodes": int(data.total_episodes), "steps": int(data.total_steps),
             "return_mean": round(float(np.mean(returns)), 1)}, data.spec.env_spec.id)


def cannot_run(method: str, env_id: str) -> str | None:
    """Why ``method`` cannot be scored on ``env_id``'s dataset, or None."""
    if method == "dt+r" and local_env(env_id):
        return ("DT acts through d3rlpy's stateful wrapper, which cannot leave d3rlpy's "
                "environment; use bc or iql+r there")
    return None


def check_same_data(rows: list[dict[str, Any]], dataset: str, stamp: dict[str, Any],
                    results: Path, fix: str = "pass --results <new file> to start a table "
                                              "for this build") -> None:
    """Refuse to add rows on data other than the rows already in the results file used."""
    def say(d: dict[str, Any]) -> str:
        return f"{d['episodes']} episodes, {d['steps']} steps, mean return {d['return_mean']}"

    for row in rows:
        if row["dataset"] == dataset and row.get("data", stamp) != stamp:
            raise SystemExit(
                f"{results.name} holds {dataset} rows measured on another build of it "
                f"({say(row['data'])}; this one: {say(stamp)}); {fix}")


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a grid: the method, its data and labels, its budget, and what its rows
    record about where they were made. A finished row reads back as its run's spec
    (:meth:`of`), so rows and runs share one key and one set of file names."""

    method: str
    dataset: str
    seed: int
    steps: int
    labels: int
    variant: str = ""
    preset: str = "cpu"
    segment_len: int = SEGMENT_LEN
    horizon: int | None = None
    """Steps the scripted teacher scores from a segment's start (None: the segment)."""
    data: dict[str, Any] = dataclasses.field(default_factory=dict)
    threads: int = 1
    figures: str = ""
    checkpoint_every: int = 0
    track_best: bool = False
    device: str = "cpu"
    """Where the run trains: "cpu" or "cuda" (rows older than the field ran on the CPU)."""
    machine: str = ""
    date: str = ""
    command: str = ""
    precision: str = "fp32"
    """What OPPO computed its products in, "fp32" or "bf16" (``--precision auto`` resolved on
    the machine that ran it; rows older than the field trained in fp32, as do the d3rlpy
    baselines)."""

    @classmethod
    def of(cls, row: dict[str, Any]) -> RunSpec:
        """The spec behind a results row (rows older than a field have its default)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in row.items() if k in names})

    @property
    def teacher_horizon(self) -> int:
        from tables import teacher  # benchmarks/tables.py

        return teacher(vars(self))

    @property
    def key(self) -> tuple[Any, ...]:
        """What names the run (the key its results rows are found by)."""
        from tables import run_of  # benchmarks/tables.py

        return run_of(vars(self), self.method)

    def label_tag(self, seed: bool = True) -> str:
        """The labels' part of file names and dataset ids: count, seed (unless ``seed`` is
        False) and, when not the default, segment length and horizon, so runs with other
        labels never reuse these."""
        k, horizon = self.segment_len, self.teacher_horizon
        return (f"l{self.labels}" + (f"-s{self.seed}" if seed else "")
                + (f"-k{k}" if k != SEGMENT_LEN else "")
                + (f"-h{horizon}" if horizon != k else ""))

    def run_tag(self, seed: bool = True) -> str:
        """Labels, budget and preset as one file-name part, so runs that differ in any of
        them never share a model file or a figure."""
        return f"{self.label_tag(seed)}-{self.steps}-{self.preset}"

    @property
    def final_model_file(self) -> Path:
        """Where an OPPO run keeps its final model."""
        name = f"{self.method}{'[' + self.variant + ']' if self.variant else ''}"
        return RUNS / slug(self.dataset) / f"{name}-{self.run_tag()}.zip"

    @property
    def baseline_stem(self) -> Path:
        """Where a d3rlpy baseline keeps its checkpoint and policy (suffixes added)."""
        return RUNS / slug(self.dataset) / f"{self.method}-{self.run_tag()}"

    @property
    def progress_file(self) -> Path:
        """A run's record of its checkpoint (steps done, seconds spent): OPPO's beside its
        model file, a d3rlpy baseline's the ``.json`` beside its weights."""
        if self.method in ("oppo", "oppo-a"):
            final = self.final_model_file
            return final.with_name(final.stem + ".progress.json")
        return self.baseline_stem.with_suffix(".json")


def load_results(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


_append_lock = threading.Lock()


def append_results(rows: list[dict[str, Any]], path: Path) -> None:
    with _append_lock, path.open("a") as fh:
        for row in rows:
            fh.write(json.dumps(row) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def write_atomically(path: Path, text: str) -> None:
    """Write beside ``path``, then rename into place: a reader sees the old or the new file."""
    from oppo_sb.save_util import atomic_bytes

    atomic_bytes(path, text.encode())


def invocation() -> str:
    """This run's command line, as the tables print it."""
    return "python benchmarks/harness.py " + shlex.join(sys.argv[1:])


def machine(device: str = "cpu") -> str:
    """The CPU (model, family, vector and matrix units) and core count, and the GPU's name
    when runs train on CUDA."""
    from oppo_sb.device import cpu_description

    where = f"{cpu_description()}, {os.cpu_count()} cores"
    if device == "cuda":
        import torch

        where += f"; {torch.cuda.get_device_name(0)}"
    return where


def oppo_config(spec: RunSpec) -> dict[str, Any]:
    """The dataset's paper config, the preset's overrides, the variant's, and warm-up scaled
    to the budget (the paper warms up over 10% of its steps)."""
    from tables import dataset_config, variant_values  # benchmarks/tables.py

    values = {**dataset_config(spec.dataset), **PRESETS[spec.preset]}
    values["warmup_steps"] = min(values.get("warmup_steps", 10_000), max(spec.steps // 10, 1))
    if spec.method == "oppo-a":
        values["alpha"] = 0.0
    values.update(variant_values(spec.variant))
    return values


def figures_for(results: Path) -> Path:
    """Where a results file's z-space figures go: benchmarks/figures for the main one, a
    folder of its own for any other, so two tables never overwrite each other's pictures."""
    return FIGURES if results.resolve() == MAIN_RESULTS else FIGURES / results.stem


def slug(dataset: str) -> str:
    """A dataset alias or Minari id as one file-name component."""
    return dataset.replace("/", "_")


def _threads(count: int) -> None:
    import torch

    torch.set_num_threads(count)


# ---------------------------------------------------------------------------------- jobs
def preferences_for(spec: RunSpec, data: Any) -> Any:
    """The scripted labels every method of this (dataset, labels, seed) shares."""
    from oppo_sb import PreferenceSet, scripted_preferences

    path = RUNS / "prefs" / f"{slug(spec.dataset)}-{spec.label_tag()}.zip"
    if path.exists():
        return PreferenceSet.load(path)
    prefs = scripted_preferences(data, spec.labels, spec.segment_len, seed=spec.seed,
                                 horizon=spec.teacher_horizon)
    prefs.save(path)
    return prefs


def _row(spec: RunSpec, method: str, wall: float, **fields: Any) -> dict[str, Any]:
    return {**{k: getattr(spec, k) for k in ("dataset", "seed", "steps", "labels", "variant",
                                             "preset", "segment_len", "data")},
            "horizon": spec.teacher_horizon, "method": method, **fields,
            "wall_s": round(wall, 1), "machine": spec.machine, "precision": spec.precision,
            "date": spec.date, "command": spec.command}


def _score_row(spec: RunSpec, method: str, returns: list[float], wall: float,
               refs: tuple[float, float] | None, **extra: Any) -> dict[str, Any]:
    import numpy as np

    from oppo_sb.minari_io import normalized_score, normalized_std

    mean, std = float(np.mean(returns)), float(np.std(returns))
    return {**_row(spec, method, wall, score=mean, score_std=std,
                   normalized=normalized_score(mean, refs),
                   normalized_std=normalized_std(std, refs),
                   returns=[float(r) for r in returns]), **extra}


def fresh_pairs(spec: RunSpec, data: Any) -> Any:
    """The dataset's fresh pairs (:data:`TEST_PAIRS`), made once and shared by every run."""
    from oppo_sb import PreferenceSet, scripted_preferences

    tag = dataclasses.replace(spec, labels=TEST_PAIRS, seed=TEST_LABEL_SEED).label_tag()
    path = RUNS / "prefs" / f"{slug(spec.dataset)}-test-{tag}.zip"
    if path.exists():
        return PreferenceSet.load(path)
    prefs = scripted_preferences(data, TEST_PAIRS, spec.segment_len, seed=TEST_LABEL_SEED,
                                 horizon=spec.teacher_horizon)
    prefs.save(path)
    return prefs


def prefs_row(spec: RunSpec, model: Any, data: Any, wall: float) -> dict[str, Any]:
    """How the run's learned preferences order the fresh pairs and the run's own labels:
    OPPO's by distance to z* (with z*'s norm against the embeddings'), IQL+r_psi's by its
    reward model's return (``model`` is then that reward model)."""
    from oppo_sb.analysis import preference_ordering

    test, train = fresh_pairs(spec, data), preferences_for(spec, data)
    if spec.method == "iql+rpsi":
        fields = {"accuracy": model.accuracy(data, test), "pairs": len(test),
                  "train_accuracy": model.accuracy(data, train)}
    else:
        fields = {**dataclasses.asdict(preference_ordering(model, data, test)),
                  "train_accuracy": preference_ordering(model, data, train).accuracy}
    return _row(spec, "prefs", wall, of=spec.method, **fields)


def final_evaluation(policy: Any, env_id: str) -> tuple[Any, Any]:
    """(returns, successes) of the final policy: 10 episodes, 50 on the manipulation tasks."""
    from oppo_sb.envs.evaluation import evaluate_episodes

    episodes = ROBOT_EVAL_EPISODES if local_env(env_id) else EVAL_EPISODES
    return evaluate_episodes(policy, env_id, episodes, EVAL_SEED, n_envs=EVAL_EPISODES)


def local_env(env_id: str) -> bool:
    """An env this package registers (d3rlpy's environment cannot make it)."""
    return env_id.startswith("oppo_sb/")


class ScriptedPolicy:
    """A TorchScript policy (d3rlpy's ``save_policy``) behind SB3's ``predict``."""

    def __init__(self, path: Path) -> None:
        import warnings

        import torch

        with warnings.catch_warnings():  # d3rlpy 2.8 exports TorchScript only
            warnings.simplefilter("ignore", DeprecationWarning)
            self.module = torch.jit.load(str(path), map_location="cpu")

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[Any, None]:
        import torch

        with torch.no_grad():
            obs = torch.as_tensor(observation, dtype=torch.float32)
            return self.module(obs).numpy(), None


def job_oppo(spec: RunSpec) -> list[dict[str, Any]]:
    from oppo_sb import OPPOConfig
    from oppo_sb.analysis import context_use, plot_z_space, z_space
    from oppo_sb.minari_io import as_trajectory_dataset

    data = as_trajectory_dataset(f"minari:{spec.dataset}")
    prefs = preferences_for(spec, data)
    config = OPPOConfig.from_dict(oppo_config(spec))
    env_id = data.env_spec.id
    model, progress = train_resumably(spec, data, prefs, config, env_id)
    wall = progress["wall_s"]
    returns, successes = final_evaluation(model, env_id)
    extra: dict[str, Any] = {"config": config.to_dict(),
                             "context_use": dataclasses.asdict(context_use(model, data))}
    if progress.get("best") is not None:
        extra["best_eval"] = progress["best"]
    if progress.get("curve"):
        extra["eval_curve"] = progress["curve"]
    if progress.get("context_curve"):
        extra["context_curve"] = progress["context_curve"]
    if successes is not None:
        extra["success_rate"] = float(successes.mean())
    rows = [_score_row(spec, spec.method, returns.tolist(), wall, data.ref_scores, **extra),
            prefs_row(spec, model, data, wall)]
    rows += deployment_rows(spec, model, data, wall)
    if spec.method == "oppo":
        rows += extreme_rows(spec, model, data, wall)
        if spec.seed == 0 and not spec.variant:
            space = z_space(model, data, segments=1000, seed=0)
            folder = Path(spec.figures)
            folder.mkdir(parents=True, exist_ok=True)
            figure = folder / f"zspace-{slug(spec.dataset)}-{spec.run_tag(seed=False)}.png"
            try:
                plot_z_space(space, figure, title=f"{spec.dataset}: z* among 1000 windows")
                picture: str | None = str(figure.relative_to(HERE))
            except Exception as exc:  # matplotlib missing: keep the numbers
                print(f"no figure: {exc}", file=sys.stderr)
                picture = None
            base = {k: v for k, v in rows[0].items()
                    if k not in ("success_rate", "context_use", "best_eval", "eval_curve",
                                 "context_curve")}
            rows.append({**base, "method": "zspace", "percentile": space.percentile,
                         "near_return": space.near_return(),
                         "mean_window_return": float(space.returns.mean()),
                         "figure": picture})
    return rows


def saved_model_parser(description: str, seed: int, seed_help: str) -> argparse.ArgumentParser:
    """The command line of a script that studies one saved model on its dataset
    (``--dataset``, ``--model``, ``--seed``, ``--threads``; the script adds its own)."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--dataset", required=True, help="a local Minari id or alias")
    parser.add_argument("--model", required=True, help="a saved OPPO model file")
    parser.add_argument("--seed", type=int, default=seed, help=seed_help)
    parser.add_argument("--threads", type=int, default=1)
    return parser


def load_saved_model(args: argparse.Namespace, tool: str) -> tuple[Any, Any]:
    """(dataset, model) named by :func:`saved_model_parser`'s arguments, with torch on
    ``--threads``; an unknown dataset or a missing or corrupt model file exits in one line."""
    from oppo_sb import OPPO
    from oppo_sb.errors import OPPOError
    from oppo_sb.minari_io import as_trajectory_dataset

    _threads(args.threads)
    try:
        return as_trajectory_dataset(f"minari:{args.dataset}"), OPPO.load(args.model)
    except OPPOError as exc:
        raise SystemExit(f"{tool}: {exc}") from None


def context_returns(model: Any, env_id: str, contexts: dict[str, Any],
                    episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED) -> dict[str, Any]:
    """Each named context's returns: the policy deployed with it for ``episodes`` episodes
    from env seed ``seed`` (one env per episode)."""
    return {name: returns for name, (returns, _) in
            context_episodes(model, env_id, contexts, episodes, seed).items()}


def context_episodes(model: Any, env_id: str, contexts: dict[str, Any],
                     episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED
                     ) -> dict[str, tuple[Any, Any]]:
    """Each named context's (returns, successes) as :func:`context_returns` runs them
    (successes None where the env reports none)."""
    from oppo_sb.envs.evaluation import evaluate_episodes

    outcomes = {}
    for name, z in contexts.items():
        with model.using_context(z):
            outcomes[name] = evaluate_episodes(model, env_id, episodes, seed, n_envs=episodes)
    return outcomes


def context_rows(spec: RunSpec, model: Any, data: Any, wall: float,
                 contexts: dict[str, Any]) -> list[dict[str, Any]]:
    """The final policy evaluated under each named context (``<method>@<name>`` rows, with
    the success rate where the env reports one)."""
    return [_score_row(spec, f"{spec.method}@{name}", returns.tolist(), wall, data.ref_scores,
                       **({} if successes is None else
                          {"success_rate": float(successes.mean())}))
            for name, (returns, successes)
            in context_episodes(model, data.env_spec.id, contexts).items()]


def deployment_rows(spec: RunSpec, model: Any, data: Any, wall: float
                    ) -> list[dict[str, Any]]:
    """The final policy deployed with z* rescaled to the dataset embeddings' norm and with
    the dataset embedding nearest to z* (``<method>@z*-rescaled``, ``<method>@z-nearest``)."""
    from oppo_sb.analysis import deployment_contexts

    return context_rows(spec, model, data, wall, deployment_contexts(model, data))


EXTREMES = ("z_high", "z_low", "z_high_traj", "z_low_traj")
"""Contexts of table (b): the embeddings of the best and worst segment of K steps, and of the
best and worst whole trajectory (the paper's definition)."""


def extreme_rows(spec: RunSpec, model: Any, data: Any, wall: float,
                 names: tuple[str, ...] = EXTREMES) -> list[dict[str, Any]]:
    """The final policy under each of ``names`` (of :data:`EXTREMES`; ``oppo@z_high`` ...),
    embedding only the segments or trajectories those need."""
    contexts: dict[str, Any] = {}
    if {"z_high", "z_low"} & set(names):
        best, worst = data.extreme_segments(model.config.context_len)
        contexts.update(z_high=model.encode(best)[0], z_low=model.encode(worst)[0])
    if {"z_high_traj", "z_low_traj"} & set(names):
        high, low = model.encode_episodes(data, data.extreme_episodes())
        contexts.update(z_high_traj=high, z_low_traj=low)
    return context_rows(spec, model, data, wall, {n: contexts[n] for n in names})


def train_resumably(spec: RunSpec, data: Any, prefs: Any, config: Any,
                    env_id: str | None = None) -> tuple[Any, dict[str, Any]]:
    """Train an OPPO run in chunks of ``checkpoint_every`` steps, saving a checkpoint after
    each, so a run longer than one sitting finishes over several: a rerun resumes from the
    checkpoint, bit-exact (``learn(reset_num_timesteps=False)`` restores every RNG). With
    ``track_best`` each checkpoint is also evaluated and the best score kept (the public
    code reports that best-so-far figure; it is optimistic: the best of many noisy
    evaluations), and every evaluation is listed as [step, normalised score] in "curve"
    (raw without reference scores), so a decline after the best can be told from the luck
    of one evaluation, and [step, own, same-episode, shuffled] action errors (table f's) in
    "context_curve". Returns the final model and {"wall_s", "step", "best", "curve",
    "context_curve"} ("curve" only with ``track_best``, and only for a run that kept it
    from its start)."""
    from oppo_sb import OPPO
    from oppo_sb.analysis import context_use
    from oppo_sb.envs.evaluation import evaluate_returns
    from oppo_sb.minari_io import normalized_score
    from oppo_sb.training import train

    final = spec.final_model_file
    progress_file = spec.progress_file
    progress: dict[str, Any] = {"wall_s": 0.0, "step": 0, "best": None}
    if spec.track_best:  # from the first step only: a curve begun midway has no first half
        progress["curve"] = []
    if progress_file.exists():
        progress = json.loads(progress_file.read_text())
        began = progress.get("precision", "fp32")  # files older than the field
        if began != spec.precision:  # one row, one precision: never finish a run in another
            raise SystemExit(f"{final.stem} began in {began}; resume it with --precision "
                             f"{began}, or delete {progress_file.name} and its checkpoint "
                             "to start it again")
    progress["precision"] = spec.precision
    if final.exists():  # trained, but its rows were never written
        model = OPPO.load(final, device=spec.device, precision=spec.precision)
        if model.config != config:
            raise SystemExit(f"{final} was trained with another config; delete it (and "
                             f"{progress_file.name}) to start this run again")
        return model, progress

    def record(model: Any, seconds: float) -> None:
        progress["wall_s"] = round(progress["wall_s"] + seconds, 1)
        progress["step"] = model.num_timesteps
        if spec.track_best and env_id is not None:
            returns = evaluate_returns(model, env_id, EVAL_EPISODES, EVAL_SEED,
                                       n_envs=EVAL_EPISODES)
            score = float(returns.mean())
            normalized = normalized_score(score, data.ref_scores)
            best = progress["best"]
            if best is None or score > best["score"]:
                progress["best"] = {"step": model.num_timesteps, "score": score,
                                    "normalized": normalized}
            if "curve" in progress:  # absent when resuming a run begun before curves
                progress["curve"].append(
                    [model.num_timesteps, score if normalized is None else normalized])
            # What the policy reads in z at this checkpoint (a run resumed from before this
            # figure begins it midway; its first step says where).
            use = context_use(model, data)
            progress.setdefault("context_curve", []).append(
                [model.num_timesteps, use.own, use.episode, use.shuffled])
        write_atomically(progress_file, json.dumps(progress))

    model = train(data, prefs, config, spec.steps, final, seed=spec.seed,
                  device=spec.device, precision=spec.precision,
                  checkpoint_every=spec.checkpoint_every or 0, after_chunk=record)
    return model, progress


def job_d3rlpy(spec: RunSpec) -> list[dict[str, Any]]:
    from oppo_sb.minari_io import (
        as_trajectory_dataset,
        load_minari,
        minari_ref_scores,
        resolve_dataset_id,
    )

    if not D3RLPY_PYTHON.exists():
        raise SystemExit("d3rlpy's environment is missing; create it with "
                         "'bash benchmarks/minari_consumers.sh <dataset id>'")
    dataset_id = resolve_dataset_id(f"minari:{spec.dataset}")
    source = load_minari(spec.dataset)
    env_id = source.spec.env_spec.id
    here = local_env(env_id)  # d3rlpy exports its policy, evaluated in this environment
    reason = cannot_run(spec.method, env_id)
    if reason:
        raise SystemExit(f"{spec.method} on {spec.dataset}: {reason}")
    extra: dict[str, Any] = {}
    started = time.perf_counter()
    labelled = None  # the source data as trajectories, read once for IQL+r_psi
    if spec.method == "iql+rpsi":
        labelled = as_trajectory_dataset(f"minari:{dataset_id}")
        dataset_id, extra = relabelled(spec, dataset_id, labelled)
    algo = spec.method.split("+")[0]
    cfg = oppo_config(dataclasses.replace(spec, method="oppo", variant=""))
    cmd = [str(D3RLPY_PYTHON), str(HERE / "d3rlpy_baselines.py"), algo, dataset_id,
           "--seed", str(spec.seed), "--steps", str(spec.steps),
           "--episodes", "0" if here else str(EVAL_EPISODES), "--eval-seed", str(EVAL_SEED),
           "--context-len", str(cfg.get("context_len", 20)),
           "--n-layer", str(cfg.get("n_layer", 3)), "--embed-dim", str(cfg.get("embed_dim", 128)),
           "--device", "cuda:0" if spec.device == "cuda" else "cpu:0"]
    stem = spec.baseline_stem
    policy_file = stem.with_name(stem.name + ".pt")
    if spec.checkpoint_every:  # a rerun resumes from the last save, bit-exact
        cmd += ["--checkpoint", str(stem), "--checkpoint-every", str(spec.checkpoint_every)]
    if here:
        policy_file.parent.mkdir(parents=True, exist_ok=True)
        cmd += ["--save-policy", str(policy_file)]
    done = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("{")]
    if done.returncode != 0 or not lines:
        how = (f"killed by signal {-done.returncode}" if done.returncode < 0
               else f"exit status {done.returncode}")
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:]
        raise RuntimeError(f"{' '.join(cmd)} failed ({how}): {tail}")
    out = json.loads(lines[-1])
    returns = out["returns"]
    if here:
        scores, successes = final_evaluation(ScriptedPolicy(policy_file), env_id)
        returns = scores.tolist()
        if successes is not None:
            extra["success_rate"] = float(successes.mean())
    # this sitting's whole job, plus the training of the sittings before it (as OPPO's rows)
    wall = time.perf_counter() - started + out["earlier_train_wall_s"]
    rows = [_score_row(spec, spec.method, returns, wall, minari_ref_scores(source),
                       train_wall_s=out["train_wall_s"], d3rlpy=out["d3rlpy"],
                       target_return=out["target_return"], **extra)]
    if labelled is not None:
        rows.append(reward_prefs_row(spec, labelled, wall))
    return rows


def reward_model_file(spec: RunSpec) -> Path:
    """Where IQL+r_psi keeps the reward model fitted to its labels."""
    return RUNS / slug(spec.dataset) / f"reward-{spec.label_tag()}.zip"


def reward_prefs_row(spec: RunSpec, data: Any, wall: float) -> dict[str, Any]:
    from oppo_sb.reward import RewardModel

    model = RewardModel.load(reward_model_file(spec), device="cpu")
    return prefs_row(spec, model, data, wall)


def relabelled(spec: RunSpec, dataset_id: str, data: Any) -> tuple[str, dict[str, Any]]:
    """Fit the Bradley-Terry model on this run's labels (drawn from ``data``, the dataset's
    trajectories) and relabel the dataset (cached)."""
    from oppo_sb.minari_io import local_ids
    from oppo_sb.reward import RewardModel, relabel_with_preferences, relabelled_id

    target = relabelled_id(dataset_id, f"rpsi-{spec.label_tag()}")
    model_file = reward_model_file(spec)
    if target in local_ids() and model_file.exists():
        return target, {"reward_model": RewardModel.load(model_file, device="cpu").metrics}
    prefs = preferences_for(spec, data)
    _, _, metrics = relabel_with_preferences(
        dataset_id, prefs, target, save_to=model_file, replace=True, seed=spec.seed,
        device="cpu", steps=REWARD_MODEL_STEPS)
    return target, {"reward_model": metrics}


def run_job(spec: RunSpec) -> list[dict[str, Any]]:
    _threads(spec.threads)
    spec = dataclasses.replace(spec, machine=machine(spec.device))  # the node it runs on
    if spec.method in ("oppo", "oppo-a"):
        import torch

        from oppo_sb.device import resolve_precision

        # "auto" resolves on the node that trains (its row records what it chose)
        spec = dataclasses.replace(spec, precision=resolve_precision(
            spec.precision, torch.device(spec.device)))
        return job_oppo(spec)
    return job_d3rlpy(spec)


# --------------------------------------------------------------------------------- driver
def describe(row: dict[str, Any]) -> str:
    """A result row in a few words, as the driver prints it."""
    if row["method"] == "prefs":
        own = (f" ({row['train_accuracy']:.0%} of its own labels)"
               if "train_accuracy" in row else "")
        return f"{row['of']} orders {row['accuracy']:.0%} of {row['pairs']} fresh pairs{own}"
    return (f"{row['method']} " + (f"{row['normalized']:.1f}" if row.get("normalized") is not None
                                   else f"return {row['score']:.1f}")
            + (f" success {row['success_rate']:.0%}" if "success_rate" in row else ""))


def check_device(args: argparse.Namespace) -> None:
    """One line, before any run starts, where ``--device``, ``--gpus-per-run`` and
    ``--precision`` disagree with each other or with this machine."""
    if args.gpus_per_run and args.device != "cuda":
        raise SystemExit("--gpus-per-run reserves GPUs that runs on the CPU would not use; "
                         "add --device cuda")
    if args.device == "cuda" and not args.address:
        import torch

        if not torch.cuda.is_available():
            raise SystemExit("--device cuda: this machine has no CUDA GPU that torch can use; "
                             "use --device cpu, or a Ray cluster with GPUs (--address, "
                             "--gpus-per-run)")
    if args.precision == "bf16" and not args.address:
        from oppo_sb.device import resolve_device, resolve_precision
        from oppo_sb.errors import OPPOError

        try:
            resolve_precision("bf16", resolve_device(args.device))
        except OPPOError as exc:
            raise SystemExit(f"--precision bf16: {exc}") from None


def command_run(args: argparse.Namespace) -> None:
    methods = args.methods.split(",")
    for method in methods:
        if method not in METHODS:
            raise SystemExit(f"unknown method {method!r}; choose from {', '.join(METHODS)}")
    check_device(args)
    rows = load_results(args.results)
    done = {RunSpec.of(r).key for r in rows if r["method"] in METHODS}
    facts = {d: data_stamp(d) for d in args.datasets.split(",")}
    stamps = {d: stamp for d, (stamp, _) in facts.items()}
    for dataset, stamp in stamps.items():
        check_same_data(rows, dataset, stamp, args.results)
    specs: list[RunSpec] = []
    refused: dict[str, None] = {}  # one line per method and dataset, in order
    for dataset, method, labels, variant, seed in itertools.product(
            stamps, methods, [int(n) for n in args.labels.split(",")], args.variant or [""],
            [int(s) for s in args.seeds.split(",")]):
        if variant and method != "oppo":
            continue
        reason = cannot_run(method, facts[dataset][1])
        if reason:
            refused.setdefault(f"skip {method} on {dataset}: {reason}", None)
            continue
        spec = RunSpec(method, dataset, seed, args.steps, labels, variant, args.preset,
                       args.segment_len, args.horizon, stamps[dataset], args.threads,
                       str(figures_for(args.results)), args.checkpoint_every,
                       args.track_best, args.device, machine(),
                       datetime.date.today().isoformat(),
                       invocation(), args.precision if method in ("oppo", "oppo-a") else "fp32")
        if spec.key in done:
            print(f"skip {method} {dataset} seed {seed} (in {args.results})", flush=True)
            continue
        specs.append(spec)
    for line in refused:
        print(line, flush=True)
    print(f"{len(specs)} runs to do", flush=True)
    for spec in specs:
        print(f"  {spec_label(spec)}: {checkpoint_state(spec)}", flush=True)
    if args.dry_run:
        return

    def say(line: str) -> None:
        # One write per line, so the pool's threads never interleave inside a line.
        sys.stdout.write(line + "\n")
        sys.stdout.flush()

    started: dict[str, float] = {}

    def begin(spec: RunSpec) -> None:
        started[spec_label(spec)] = time.perf_counter()
        say(f"start {spec_label(spec)}")

    def finish(spec: RunSpec, rows: list[dict[str, Any]]) -> None:
        append_results(rows, args.results)  # by the driver only, once per finished run
        scores = ", ".join(describe(r) for r in rows if r["method"] != "zspace")
        label = spec_label(spec)
        say(f"done {label} in {time.perf_counter() - started.get(label, time.perf_counter()):.0f}"
            f"s: {scores}")

    failed: list[str] = []

    def fail(spec: RunSpec, reason: str) -> None:
        failed.append(f"{spec_label(spec)}: {reason}")
        say(f"FAILED {spec_label(spec)}: {reason}")

    scheduler = args.scheduler
    if scheduler == "auto":
        scheduler = "ray" if ray_installed() else "local"
        if scheduler == "local" and specs:
            say("hint: pip install 'oppo-sb[ray]' to run the grid on Ray (all local cores, or a "
                "cluster with --address)")
    if scheduler == "ray":
        from ray_grid import run_on_ray  # benchmarks/ray_grid.py

        if args.device == "cuda" and not args.gpus_per_run:
            raise SystemExit("--device cuda on Ray: give each run a share of a GPU with "
                             "--gpus-per-run (0.25 puts four runs on one GPU)")

        run_on_ray(specs, args.address, args.gpus_per_run, job_command, launch, RunError, begin,
                   finish, fail, say)
    else:
        def one(spec: RunSpec) -> None:
            begin(spec)
            try:
                finish(spec, launch(*job_command(spec)))
            except RunError as exc:
                fail(spec, str(exc))

        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(one, specs))
    if failed:
        say(f"{len(failed)} of {len(specs)} runs failed:")
        for line in failed:
            say(f"  {line}")


def checkpoint_state(spec: RunSpec) -> str:
    """Where a run would begin: afresh, or at its checkpoint (steps done, time spent)."""
    meta = spec.progress_file
    try:
        progress = json.loads(meta.read_text())
        step, wall = int(progress["step"]), float(progress["wall_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return "starts afresh"
    rate = f", {step / wall:.3g} steps/s" if wall > 0 else ""
    return (f"resumes at step {step:,} of {spec.steps:,} ({wall / 3600:.2f} h so far{rate}; "
            f"{meta.name})")


def spec_label(spec: RunSpec) -> str:
    return f"{spec.method} {spec.dataset} seed {spec.seed} labels {spec.labels} " \
        f"{spec.variant}".strip()


class RunError(RuntimeError):
    """A run's job exited with an error (the message is its last lines of stderr)."""


def job_command(spec: RunSpec) -> tuple[list[str], dict[str, str]]:
    """The child process that runs one spec: ``harness.py job <spec>``, and its environment."""
    return ([sys.executable, str(Path(__file__).resolve()), "job",
             json.dumps(dataclasses.asdict(spec))],
            {**os.environ, "OMP_NUM_THREADS": str(spec.threads)})


def launch(argv: list[str], env: dict[str, str]) -> list[dict[str, Any]]:
    """Run one :func:`job_command` child process (which dies with its parent, so a killed
    worker leaves no orphan writing the run's checkpoint); its result rows, or
    :class:`RunError`."""
    if not Path(argv[1]).exists():
        raise RunError(f"{platform.node()} has no {argv[1]}: every node needs the project at "
                        "the same path")
    child = subprocess.run(argv, capture_output=True, text=True, env=env)
    lines = [ln for ln in child.stdout.splitlines() if ln.startswith("[")]
    if child.returncode != 0 or not lines:
        tail = child.stderr.strip().splitlines()[-3:] or [f"exit code {child.returncode}"]
        raise RunError(" | ".join(tail))
    return json.loads(lines[-1])


def _die_with_parent() -> None:
    """Linux: this process is killed when the one that started it dies."""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        parent = os.getppid()
        ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # it died before the call
            os._exit(1)


def ray_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None


def command_deploy(args: argparse.Namespace) -> None:
    """Add the deployment-variant rows (:func:`deployment_rows`), the extreme-context rows
    (:func:`extreme_rows`), the ``prefs`` rows and the same-episode context-use figure
    (``context`` rows) of finished OPPO runs that lack them, from each run's saved final
    model (runs from before the harness made them)."""
    from oppo_sb import OPPO
    from oppo_sb.analysis import context_use
    from oppo_sb.minari_io import as_trajectory_dataset

    _threads(args.threads)
    rows = load_results(args.results)
    data = functools.cache(lambda dataset: as_trajectory_dataset(f"minari:{dataset}"))
    # one model in memory at a time, read once for both passes below
    model = functools.lru_cache(maxsize=1)(lambda path: OPPO.load(path, device="cpu"))

    present: dict[tuple[Any, ...], set[str]] = {}  # run key -> its rows' methods
    for r in rows:
        key = RunSpec.of({**r, "method": r.get("of", r["method"].split("@")[0])}).key
        present.setdefault(key, set()).add(r["method"])

    def missing(run: RunSpec) -> tuple[bool, tuple[str, ...]]:
        """Whether the run lacks its deployment rows, and which extreme contexts it lacks
        (older runs have the segment rows but not the trajectory ones)."""
        have = present.get(run.key, set())
        extremes = tuple(n for n in EXTREMES if f"oppo@{n}" not in have) \
            if run.method == "oppo" else ()
        return f"{run.method}@z-nearest" not in have, extremes

    def saved(run: RunSpec) -> bool:
        return (run.final_model_file if run.method != "iql+rpsi"
                else reward_model_file(run)).exists()

    scored = [RunSpec.of(r) for r in rows if r["method"] in ("oppo", "oppo-a", "iql+rpsi")]
    # Saved models are named by run, not by build: measure only on the build the rows used.
    for dataset in sorted({run.dataset for run in scored if saved(run)}):
        check_same_data(rows, dataset, data_stamp(dataset)[0], args.results,
                        "deploy its runs where their build and saved models are")
    runs = [run for run in scored if run.method != "iql+rpsi" and saved(run)]
    todo = [(run, *need) for run in runs if any(need := missing(run))]
    walls = {RunSpec.of(r).key: r["wall_s"] for r in rows}
    for run, deploy, extremes in todo:
        made = dataclasses.replace(run, command=invocation(),
                                   date=datetime.date.today().isoformat())
        oppo, trajectories = model(run.final_model_file), data(run.dataset)
        added = deployment_rows(made, oppo, trajectories, walls[run.key]) if deploy else []
        if extremes:
            added += extreme_rows(made, oppo, trajectories, walls[run.key], extremes)
        append_results(added, args.results)
        print(f"{run.method} {run.dataset} seed {run.seed} {run.variant}: " + ", ".join(
            describe(r) for r in added), flush=True)
    print(f"{len(todo)} runs deployed", flush=True)

    unscored = [run for run in scored if "prefs" not in present.get(run.key, set())
                and saved(run)]
    for run in unscored:
        made = dataclasses.replace(run, command=invocation(),
                                   date=datetime.date.today().isoformat())
        if run.method == "iql+rpsi":
            row = reward_prefs_row(made, data(run.dataset), walls[run.key])
        else:
            row = prefs_row(made, model(run.final_model_file), data(run.dataset),
                            walls[run.key])
        append_results([row], args.results)
        print(f"{run.method} {run.dataset} seed {run.seed} {run.variant}: {describe(row)}",
              flush=True)
    print(f"{len(unscored)} runs scored on fresh pairs", flush=True)

    # Runs from before the same-episode figure: measured again on their saved final model.
    unmeasured = [run for r in rows if r["method"] in ("oppo", "oppo-a")
                  and "context_use" in r and "episode" not in r["context_use"]
                  and "context" not in present.get((run := RunSpec.of(r)).key, set())
                  and saved(run)]
    for run in unmeasured:
        made = dataclasses.replace(run, command=invocation(),
                                   date=datetime.date.today().isoformat())
        use = context_use(model(run.final_model_file), data(run.dataset))
        append_results([_row(made, "context", walls[run.key], of=run.method,
                             context_use=dataclasses.asdict(use))], args.results)
        print(f"{run.method} {run.dataset} seed {run.seed} {run.variant}: action error own "
              f"{use.own:.4f}, same episode {use.episode:.4f}, shuffled {use.shuffled:.4f}",
              flush=True)
    print(f"{len(unmeasured)} runs' context use measured again", flush=True)


def command_job(args: argparse.Namespace) -> None:
    _die_with_parent()
    print(json.dumps(run_job(RunSpec(**json.loads(args.spec)))))


def arguments() -> argparse.ArgumentParser:
    """The command line: ``run``, ``job``, ``table``, ``aim`` and ``deploy``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run what is missing from the results file")
    run.add_argument("--datasets", default="hopper-medium,hopper-medium-replay")
    run.add_argument("--methods", default=",".join(METHODS))
    run.add_argument("--seeds", default="0,1,2")
    run.add_argument("--steps", type=int, default=5000, help="gradient steps, every method")
    run.add_argument("--labels", default="1000", help="scripted pairs (comma-separated)")
    run.add_argument("--segment-len", type=int, default=SEGMENT_LEN)
    run.add_argument("--horizon", type=int, default=None,
                     help="the scripted teacher scores this many steps from a segment's start "
                     "(default: the segment; the public OPPO code: 200)")
    run.add_argument("--variant", action="append", help="OPPO config overrides k=v[,k=v]")
    run.add_argument("--preset", choices=tuple(PRESETS), default="cpu")
    run.add_argument("--jobs", type=int, default=1, help="runs at a time (local scheduler)")
    run.add_argument("--scheduler", choices=("auto", "ray", "local"), default="auto",
                     help="ray: Ray tasks (local cores, or --address); local: this process's "
                     "pool of --jobs; auto: ray where it is installed")
    run.add_argument("--address", default=os.environ.get("RAY_ADDRESS"),
                     help="a running Ray cluster to join (default: $RAY_ADDRESS, else start "
                     "Ray here with this machine's cores)")
    run.add_argument("--gpus-per-run", type=float, default=0.0,
                     help="GPUs a run asks Ray for (with --device cuda)")
    run.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                     help="where every run trains (OPPO and the d3rlpy baselines)")
    run.add_argument("--threads", type=int, default=1, help="torch threads per run")
    run.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                     help="OPPO's products: auto (bf16 where the CPU or GPU has bf16 "
                          "arithmetic), fp32 or bf16; recorded in each row")
    run.add_argument("--checkpoint-every", type=int, default=1000,
                     help="every run saves a checkpoint this often (steps); a rerun "
                          "resumes from it")
    run.add_argument("--track-best", action="store_true",
                     help="also evaluate each OPPO checkpoint and report the best (optimistic)")
    run.add_argument("--dry-run", action="store_true",
                     help="list the runs to do, each with where it would begin (afresh or "
                          "at its checkpoint), and stop")
    job = sub.add_parser("job")
    job.add_argument("spec")
    table = sub.add_parser("table", help="rewrite benchmarks/RESULTS.md")
    table.add_argument("--output", type=Path, default=HERE / "RESULTS.md")
    aim = sub.add_parser("aim", help="rewrite benchmarks/AIM.md: the aim against every "
                         "results file")
    aim.add_argument("--results", type=Path, action="append",
                     help="a results file (repeat; default: every benchmarks/results*.jsonl)")
    aim.add_argument("--output", type=Path, default=HERE / "AIM.md")
    use = sub.add_parser("deploy", help="add deployment-variant rows to finished OPPO runs "
                         "from their saved models")
    use.add_argument("--threads", type=int, default=1)
    for p in (run, table, use):
        p.add_argument("--results", type=Path, default=MAIN_RESULTS, help="the results file")
    return parser


def main() -> None:
    args = arguments().parse_args()
    if args.command == "run":
        command_run(args)
    elif args.command == "job":
        command_job(args)
    elif args.command == "deploy":
        command_deploy(args)
    elif args.command == "aim":
        from tables import write_aim  # benchmarks/tables.py

        files = args.results or sorted(HERE.glob("results*.jsonl"))
        write_aim({os.path.relpath(f.resolve(), ROOT): load_results(f) for f in files},
                  args.output, invocation())
    else:
        from tables import write_tables  # benchmarks/tables.py

        write_tables(load_results(args.results), args.output, invocation(),
                     os.path.relpath(args.results.resolve(), ROOT))


if __name__ == "__main__":
    main()
