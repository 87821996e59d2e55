"""The ``oppo-sb`` command: build datasets, label preferences, train, evaluate, inspect."""

from __future__ import annotations

import ast
import contextlib
import functools
import inspect
import itertools
import sys
import traceback
from collections.abc import Callable
from dataclasses import fields
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from oppo_sb.config import OPPOConfig, read_yaml_fields
from oppo_sb.device import resolve_device, resolve_precision
from oppo_sb.envs.build import Budget
from oppo_sb.errors import OPPOError
from oppo_sb.save_util import check_output
from oppo_sb.save_util import model_path as with_zip_suffix

app = typer.Typer(help="Offline Preference-guided Policy Optimization (OPPO) from the shell.",
                  no_args_is_help=True, add_completion=False, pretty_exceptions_enable=False)
datasets_app = typer.Typer(help="Local Minari datasets: list them, build D4RL-style ones.",
                           no_args_is_help=True)
app.add_typer(datasets_app, name="datasets")
console = Console()
_state = {"debug": False}

F = TypeVar("F", bound=Callable[..., Any])

EMBEDDED_STEPS = 1000
EMBEDDED_CONFIG = {"context_len": 10, "n_layer": 1, "embed_dim": 32, "learning_rate": 1e-3,
                   "warmup_steps": 100, "dropout": 0.0, "max_timestep": 64}
"""The main job without --dataset: PointGoal (oppo_sb.envs.toy), small enough for a minute."""


def _print_version(value: bool) -> None:
    if value:
        from oppo_sb import __version__

        console.print(f"oppo-sb {__version__}", highlight=False)
        raise typer.Exit()


@app.callback()
def _main(debug: bool = typer.Option(False, "--debug", help="Show Python tracebacks."),
          version: bool = typer.Option(False, "--version", callback=_print_version,
                                       is_eager=True, help="Print the version and exit.")
          ) -> None:
    _state["debug"] = debug


def friendly(func: F) -> F:
    """The CLI's one error boundary: any failure becomes one line on stderr and exit code 2
    (the traceback with --debug). Expected bad input arrives as OPPOError or OSError, whose
    line names the input and the fix; anything else is reported as unexpected."""

    @functools.wraps(func)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return func(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except Exception as exc:
            if _state["debug"]:
                traceback.print_exc()
            text = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
            if not isinstance(exc, OPPOError | OSError):
                text = (f"unexpected {type(exc).__name__}: {text[:200]} (rerun with --debug "
                        "for the traceback)")
            typer.echo(f"error: {text}", err=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def _check_counts(*checks: tuple[str, int, int]) -> None:
    """(option, value, least) triples: every count is checked before any work is done."""
    for name, value, least in checks:
        if value < least:
            raise OPPOError(f"{name} must be >= {least}, got {value}")


def _read_context(path: Path) -> np.ndarray:
    """A ``--context`` .npy file: a plain array of numbers, never a pickle."""
    if not path.is_file():
        raise OPPOError(f"--context {path} does not exist")
    try:
        z = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise OPPOError(f"--context {path} is not a .npy array of numbers ("
                        f"{str(exc).splitlines()[0][:80]}); write z with numpy.save") from None
    if not isinstance(z, np.ndarray) or not np.issubdtype(z.dtype, np.number):
        raise OPPOError(f"--context {path} must hold one array of numbers; write z with "
                        "numpy.save")
    return z


# ---------------------------------------------------------------------------------- config
def _config_docs() -> dict[str, str]:
    """Field docstrings of OPPOConfig (attribute docstrings are not kept at run time)."""
    import oppo_sb.config as module

    tree = ast.parse(inspect.getsource(module))
    docs: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ClassDef) and node.name == "OPPOConfig":
            body = node.body
            for first, second in itertools.pairwise(body):
                if isinstance(first, ast.AnnAssign) and isinstance(first.target, ast.Name) \
                        and isinstance(second, ast.Expr) \
                        and isinstance(second.value, ast.Constant):
                    docs[first.target.id] = " ".join(str(second.value.value).split())
    return docs


def _with_config_options(func: F) -> F:
    """Add one ``--field`` option per OPPOConfig field to a command (None = not given)."""
    docs = _config_docs()
    sig = inspect.signature(func)
    params = [p for p in sig.parameters.values() if p.kind != p.VAR_KEYWORD]
    for f in fields(OPPOConfig):
        kind = {"int": int, "float": float, "bool": bool, "str": str}[str(f.type)]
        flag = f"--{f.name.replace('_', '-')}"
        decls = [f"{flag}/--no-{f.name.replace('_', '-')}"] if kind is bool else [flag]
        option = typer.Option(None, *decls, help=f"{docs.get(f.name, '')} (default: "
                              f"{f.default})", rich_help_panel="OPPO config (overrides --config)")
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY,
                                        default=option, annotation=kind | None))
    func.__signature__ = sig.replace(parameters=params)  # type: ignore[attr-defined]
    return func


def _load_config(path: Path | None, overrides: dict[str, Any],
                 base: dict[str, Any] | None = None) -> OPPOConfig:
    values: dict[str, Any] = dict(base or {})
    if path is not None:
        values.update(read_yaml_fields(path))
    values.update({k: v for k, v in overrides.items() if v is not None})
    return OPPOConfig.from_dict(values)


# --------------------------------------------------------------------------------- helpers
def _dataset_option() -> Any:
    return typer.Option(None, "--dataset", "-d", help="The dataset as an option, as train "
                        "takes it (either form).")


def _one_dataset(positional: str | None, option: str | None, command: str) -> str | None:
    """The dataset given positionally or with --dataset (train's form); both must agree."""
    if positional is not None and option is not None and positional != option:
        raise OPPOError(f"two datasets given ({positional!r} and --dataset {option!r}); "
                        f"give one: oppo-sb {command} --dataset minari:<id>")
    return positional if positional is not None else option


def _required_dataset(positional: str | None, option: str | None, command: str,
                      usage: str) -> str:
    """:func:`_one_dataset` where one is required; ``usage``: the arguments after it."""
    dataset = _one_dataset(positional, option, command)
    if dataset is None:
        raise OPPOError(f"{command} needs a dataset: oppo-sb {command} minari:<id> {usage}")
    return dataset


def _dataset(spec: str) -> Any:
    from oppo_sb.minari_io import as_trajectory_dataset

    return as_trajectory_dataset(spec)


def _make_vec_env(env_id: str, n_envs: int) -> Any:
    import oppo_sb.envs  # noqa: F401  (registers the toy env)
    from oppo_sb.envs.evaluation import make_vec_env

    return make_vec_env(env_id, n_envs)


def _evaluate(model: Any, env_id: str, episodes: int, seed: int) -> tuple[float, float]:
    """Mean and std of the returns; prints the success rate for envs that report one."""
    import oppo_sb.envs  # noqa: F401
    from oppo_sb.envs.evaluation import evaluate_episodes

    returns, successes = evaluate_episodes(model, env_id, episodes, seed)
    if successes is not None:
        console.print(f"success rate {successes.mean():.0%} ({int(successes.sum())} of "
                      f"{len(successes)} episodes)", highlight=False)
    return float(returns.mean()), float(returns.std())


def _score_line(label: str, mean: float, std: float | None,
                refs: tuple[float, float] | None) -> str:
    """``label  return mean +- std  normalised ...``; no spread for single figures."""
    from oppo_sb.minari_io import normalized_score, normalized_std

    spread = f" +- {std:7.1f}" if std is not None else " " * 11
    line = f"{label:<22} return {mean:9.1f}{spread}"
    norm = normalized_score(mean, refs)
    if norm is not None and refs is not None:
        line += f"   normalised {norm:6.1f}"
        if std is not None:
            line += f" +- {normalized_std(std, refs):5.1f}"
    return line


# ----------------------------------------------------------------------------------- train
@app.command()
@friendly
@_with_config_options
def train(
    dataset: str = typer.Option(None, "--dataset", "-d", help="Minari id (minari:<id> or an "
                                "alias such as minari:hopper-medium). Default: the embedded "
                                "PointGoal task, trained in about a minute."),
    preferences: Path = typer.Option(None, "--preferences", "-p", help="An oppo-prefs folder "
                                     "or zip. Without it a scripted teacher labels pairs."),
    queries: int = typer.Option(1000, help="Scripted teacher budget (pairs) when no "
                                "--preferences are given."),
    segment_len: int = typer.Option(None, help="Scripted segment length (default: "
                                    "context_len)."),
    horizon: int = typer.Option(None, help="Scripted teacher: score a segment by the return "
                                "of this many steps from its start, as 'label --horizon' "
                                "(default: the segment length)."),
    steps: int = typer.Option(None, help="Gradient steps (default: 100000; 1000 for the "
                              "embedded task; 0 saves the untrained model). With --resume: "
                              "train until this total."),
    output: Path = typer.Option(Path("oppo_model.zip"), "--output", "-o", help="Model file."),
    config: Path = typer.Option(None, "--config", "-c", help="YAML file of OPPOConfig fields."),
    seed: int = typer.Option(0, help="Seed of the model, sampling and the scripted teacher."),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
    precision: str = typer.Option("auto", help="auto (bf16 where the CPU has AMX or "
                                  "AVX512-BF16, or the GPU bf16; else fp32), fp32 or bf16."),
    log_dir: Path = typer.Option(None, help="Write csv and tensorboard logs here."),
    eval_env: str = typer.Option(None, help="Gymnasium env id for evaluation (default: "
                                 "the dataset's env)."),
    eval_freq: int = typer.Option(0, help="Evaluate every N gradient steps (0: only at the "
                                  "end)."),
    eval_episodes: int = typer.Option(10, help="Episodes per evaluation (0: no evaluation)."),
    checkpoint_freq: int = typer.Option(0, help="Save a checkpoint every N steps next to "
                                        "--output (0: never)."),
    resume: Path = typer.Option(None, help="Continue training from this model file (until "
                                "--steps in all)."),
    checkpoint_every: int = typer.Option(0, help="Save <output>.ckpt.zip every N steps; the "
                                         "same command run again continues from it, "
                                         "bit-exact (0: no checkpoint)."),
    **config_fields: Any,
) -> None:
    """Train OPPO on a dataset and preferences, save the model, report returns."""
    from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
    from stable_baselines3.common.logger import configure

    from oppo_sb.preferences import PreferenceSet, scripted_preferences
    from oppo_sb.training import checkpoint_file
    from oppo_sb.training import train as train_run

    if dataset is None:
        from oppo_sb.envs import toy_dataset

        console.print("[bold]No --dataset given: the embedded PointGoal task[/] (a point "
                      "that should reach a goal; the data mixes good, bad and random "
                      "behaviour).")
        data = toy_dataset(150, seed=0)
        base: dict[str, Any] = EMBEDDED_CONFIG
        total = EMBEDDED_STEPS if steps is None else steps
    else:
        data = _dataset(dataset)
        base, total = {}, 100_000 if steps is None else steps
    _check_counts(("--steps", total, 0), ("--eval-episodes", eval_episodes, 0),
                  ("--eval-freq", eval_freq, 0), ("--queries", queries, 1),
                  ("--checkpoint-freq", checkpoint_freq, 0), ("--seed", seed, 0),
                  ("--checkpoint-every", checkpoint_every, 0),
                  ("--segment-len", 1 if segment_len is None else segment_len, 1),
                  ("--horizon", 1 if horizon is None else horizon, 1))
    if eval_freq > 0 and eval_episodes == 0:
        raise OPPOError("--eval-freq needs --eval-episodes >= 1")
    check_output(with_zip_suffix(output), "-o")
    resolve_precision(precision, resolve_device(device))
    cfg = _load_config(config, config_fields, base)
    env_id = eval_env or (data.env_spec.id if data.env_spec is not None else None)
    if env_id is not None and eval_episodes > 0:
        _make_vec_env(env_id, 1).close()  # an env that cannot be made fails before training
    if preferences is not None:
        prefs = PreferenceSet.load(preferences)
    else:
        length = cfg.context_len if segment_len is None else segment_len
        scored = "their true return" if horizon is None or horizon == length \
            else f"the true return of the {horizon} steps from each start"
        console.print(f"[bold yellow]SCRIPTED PREFERENCES[/]: no --preferences given, so a "
                      f"scripted teacher labels {queries} pairs of {length}-step segments by "
                      f"{scored}.")
        prefs = scripted_preferences(data, queries, length, seed=seed, horizon=horizon)
    if resume is not None and (config is not None
                               or any(v is not None for v in config_fields.values())):
        raise OPPOError("--resume continues with the model file's own config; drop "
                        "--config and the config options")
    callbacks: list[Any] = []
    if eval_freq > 0:
        if env_id is None:
            raise OPPOError("--eval-freq needs an environment: pass --eval-env")
        callbacks.append(EvalCallback(_make_vec_env(env_id, 1), eval_freq=eval_freq,
                                      n_eval_episodes=eval_episodes, verbose=0))
    if checkpoint_freq > 0:
        callbacks.append(CheckpointCallback(checkpoint_freq, str(output.parent / "checkpoints"),
                                            name_prefix=output.stem))
    ckpt = checkpoint_file(output)
    if checkpoint_every and ckpt.exists():
        console.print(f"Continuing from {ckpt}.")
    elif resume is not None:
        console.print(f"Resuming {resume}.")
    console.print(f"Training on {resolve_device(device)} in "
                  f"{resolve_precision(precision, resolve_device(device))}.")
    model = train_run(data, prefs, cfg, total, output, seed=seed, device=device,
                      precision=precision, resume=resume, checkpoint_every=checkpoint_every,
                      callback=callbacks, progress_bar=True,
                      logger=None if log_dir is None else configure(str(log_dir),
                                                                    ["csv", "tensorboard"]))
    console.print(f"Saved {with_zip_suffix(output)} ({model.num_timesteps} gradient steps).")
    _report_ordering(model, data, prefs)
    if eval_episodes == 0:
        return
    if env_id is None:
        console.print("Not evaluated: the dataset records no environment to rebuild; pass "
                      "--eval-env with a Gymnasium id to evaluate.", highlight=False)
        return
    mean, std = _evaluate(model, env_id, eval_episodes, seed)
    refs = data.ref_scores
    console.print(_score_line("policy under z*", mean, std, refs), highlight=False)
    if data.rewards is None:
        return
    returns = data.episode_returns()
    for label, value in (("dataset best", returns.max()), ("dataset mean", returns.mean()),
                         ("dataset worst", returns.min())):
        console.print(_score_line(label, float(value), None, refs), highlight=False)


def _report_ordering(model: Any, data: Any, prefs: Any) -> None:
    """How z* orders the labels it trained on and the ones it held out (a wide gap: the
    labels were memorised rather than learned; more labels are the remedy)."""
    from oppo_sb.analysis import preference_ordering

    trained, held_out = model.split_preferences(prefs)
    if held_out is None:
        return
    try:  # a report: the model is saved already, so it must not turn success into failure
        seen, unseen = (preference_ordering(model, data, part) for part in (trained, held_out))
    except OPPOError as exc:
        console.print(f"z*'s ordering of the labels not reported: {exc}", highlight=False)
        return
    join = "; " if unseen.ties == unseen.pairs else " and "
    console.print(f"Preferred segment nearer z*: {_ordered(seen, 'training pairs')}{join}"
                  f"{_ordered(unseen, 'held-out ones')}; a wide gap means the labels were "
                  "memorised.", highlight=False)


def _ordered(order: Any, what: str) -> str:
    """'72.7% of the 120 training pairs (30 ties left out)', or what to say when every pair
    is a tie (nothing to order)."""
    if order.ties == order.pairs:
        return f"the {order.pairs} {what} are all ties, with nothing to order"
    ties = f" ({order.ties} {'tie' if order.ties == 1 else 'ties'} left out)" \
        if order.ties else ""
    return f"{order.accuracy:.1%} of the {order.pairs - order.ties} {what}{ties}"


# -------------------------------------------------------------------------------- evaluate
@app.command()
@friendly
def evaluate(
    model_path: Path = typer.Argument(..., help="A model file written by train."),
    episodes: int = typer.Option(10, "--episodes", "-n", help="Evaluation episodes."),
    env: str = typer.Option(None, help="Gymnasium env id (default: the dataset's env)."),
    context: str = typer.Option("z_star", help="z_star, best, worst (the dataset's best / "
                                "worst segment's embedding), best-trajectory, "
                                "worst-trajectory (its best / worst whole episode's) or a .npy "
                                "file of z."),
    dataset: str = typer.Option(None, help="Dataset for --context best/worst (default: the "
                                "model's training dataset)."),
    seed: int = typer.Option(0, help="Seed of the evaluation envs."),
) -> None:
    """Evaluate a model with SB3's evaluate_policy: raw and normalised return."""
    from oppo_sb import OPPO

    _check_counts(("--episodes", episodes, 1), ("--seed", seed, 0))
    model = OPPO.load(model_path, device="cpu")
    env_id = env or model.env_id
    if env_id is None:
        raise OPPOError("the model does not know its environment; pass --env")
    z = None
    extremes = ("best", "worst", "best-trajectory", "worst-trajectory")
    if context in extremes:
        spec = dataset or model.dataset_id
        if spec is None:
            raise OPPOError(f"--context {context} needs --dataset")
        data = _dataset(spec)
        if context.endswith("-trajectory"):
            best_episode, worst_episode = data.extreme_episodes()
            z = model.encode_episodes(data, [best_episode if context.startswith("best")
                                             else worst_episode])[0]
        else:
            best, worst = data.extreme_segments(model.config.context_len)
            z = model.encode(best if context == "best" else worst)[0]
    elif context != "z_star":
        path = Path(context)
        if path.suffix != ".npy":
            raise OPPOError(f"--context must be z_star, {', '.join(extremes)} or a .npy file, "
                            f"not {context!r}")
        z = _read_context(path)
    with model.using_context(z):
        mean, std = _evaluate(model, env_id, episodes, seed)
    console.print(f"{model_path} on {env_id}, {episodes} episodes, context {context}")
    console.print(_score_line(f"context {context}", mean, std, model.ref_scores),
                  highlight=False)


# ----------------------------------------------------------------------------------- label
@app.command()
@friendly
def label(
    dataset: str = typer.Argument(None, help="Minari id (minari:<id> or alias)."),
    dataset_option: str = _dataset_option(),
    output: Path = typer.Option(..., "--output", "-o", help="Folder (or .zip) to write."),
    queries: int = typer.Option(1000, help="Number of labelled pairs."),
    segment_len: int = typer.Option(None, help="Steps per segment (default: OPPOConfig's "
                                    "context_len K, as train uses)."),
    tie_threshold: float = typer.Option(0.0, help="Return gap at or below which a pair is a "
                                        "tie (y = 0.5)."),
    mistake_rate: float = typer.Option(0.0, help="Probability of flipping a label."),
    gamma: float = typer.Option(1.0, help="Discount of rewards inside a segment."),
    seed: int = typer.Option(0, help="Seed of the pair sampling and the mistakes."),
    horizon: int = typer.Option(None, help="Score a segment by the return of this many steps "
                                "from its start, cut at the episode's end (default: the "
                                "segment length; the public OPPO code uses 200)."),
) -> None:
    """Label segment pairs with a scripted teacher (true returns) as an oppo-prefs set."""
    from oppo_sb.preferences import check_set_output, scripted_preferences

    source = _required_dataset(dataset, dataset_option, "label", "-o prefs/")
    segment_len = OPPOConfig().context_len if segment_len is None else segment_len
    _check_counts(("--queries", queries, 1), ("--segment-len", segment_len, 1),
                  ("--seed", seed, 0), ("--horizon", 1 if horizon is None else horizon, 1))
    check_set_output(output, "-o")
    data = _dataset(source)
    prefs = scripted_preferences(data, queries, segment_len, tie_threshold, mistake_rate,
                                 gamma, seed, horizon=horizon)
    path = prefs.save(output)
    y = prefs["y"]
    console.print(f"Wrote {len(prefs)} scripted pairs to {path} (j preferred {np.mean(y == 1):.0%}"
                  f", i preferred {np.mean(y == 0):.0%}, ties {np.mean(y == 0.5):.0%}).")
    if prefs.all_ties:
        console.print("Every pair is a tie (equal returns), which OPPO cannot learn from; "
                      "under a constant reward per step score survival with --horizon H, H "
                      "above the segment length.")


@app.command()
@friendly
def annotate(
    dataset: str = typer.Argument(None, help="Minari id (minari:<id> or alias)."),
    dataset_option: str = _dataset_option(),
    output: Path = typer.Option(None, "--output", "-o", help="The set's folder: made when "
                                "new, continued when it exists."),
    queries: int = typer.Option(100, help="Number of segment pairs to ask about."),
    segment_len: int = typer.Option(None, help="Steps per segment (default: OPPOConfig's "
                                    "context_len K, as label and train use)."),
    seed: int = typer.Option(0, help="Seed of the pair sampling (label's sampler)."),
    annotator: str = typer.Option(None, help="Your name on your rows (default: login name)."),
    host: str = typer.Option("127.0.0.1", help="Address to listen on; anything but the "
                             "loopback lets other machines answer."),
    port: int = typer.Option(8765, help="Port to listen on (0: any free one)."),
    fps: float = typer.Option(10.0, help="Playback speed in frames (steps) per second."),
    report: Path = typer.Option(None, "--report", help="Print each annotator's agreement with "
                                "the scripted teacher and with the others for this set, and "
                                "exit."),
) -> None:
    """Label segment pairs yourself in a browser; every answer is saved as it is given."""
    source = _one_dataset(dataset, dataset_option, "annotate")
    if report is not None:
        return _annotation_report(report, source)
    import getpass

    from oppo_sb.annotate.server import AnnotationServer
    from oppo_sb.annotate.store import AnswerStore

    if source is None or output is None:
        raise OPPOError("annotate needs a dataset and -o: oppo-sb annotate minari:<id> -o "
                        "prefs/ (or --report prefs/)")
    segment_len = OPPOConfig().context_len if segment_len is None else segment_len
    _check_counts(("--queries", queries, 1), ("--segment-len", segment_len, 1),
                  ("--seed", seed, 0), ("--port", port, 0))
    if port > 65535 or not 0 < fps <= 240:
        raise OPPOError("need --port <= 65535 and 0 < --fps <= 240")
    if queries > 1_000_000:
        raise OPPOError(f"--queries {queries}: at most 1,000,000 pairs for people to answer")
    if annotator is None:
        try:
            annotator = getpass.getuser()
        except (KeyError, OSError):
            annotator = "annotator"
    data = _dataset(source)
    new_set = not output.exists()
    store = AnswerStore(data, output, queries, segment_len, seed, annotator)
    try:
        server = AnnotationServer(store, host, port, fps)
    except BaseException:
        if new_set:  # a failed start leaves no empty set behind
            import shutil

            shutil.rmtree(output, ignore_errors=True)
        raise
    session = server.session
    if session.media.mode != "video":
        console.print(f"Segments are shown as state and action curves: {session.media.reason}.")
    if host not in ("127.0.0.1", "localhost", "::1"):
        console.print(f"[yellow]warning:[/] listening on {host}: anyone who can reach this "
                      "machine can open the page and answer.")
    state = session.state()
    console.print(f"{annotator}: {state['done']} of {state['total']} pairs done; answers go to "
                  f"{output}. Open {server.url} (Ctrl-C stops; run the same command to go on).")
    with contextlib.suppress(KeyboardInterrupt):
        server.serve_forever()
    console.print(f"Stopped; {len(store.answered())} answers by {annotator} in {output}.")


def _annotation_report(path: Path, dataset: str | None) -> None:
    from oppo_sb.annotate.store import agreement_report
    from oppo_sb.preferences import PreferenceSet

    prefs = PreferenceSet.load(path)
    source = dataset or prefs.metadata.get("dataset_id")
    data = None
    if source is not None:
        try:
            data = _dataset(source)
        except OPPOError as exc:
            console.print(f"(dataset {source} not readable here, so no scripted teacher: {exc})")
    for line in agreement_report(prefs, data):
        console.print(line)


@app.command()
@friendly
@_with_config_options
def tune(
    dataset: str = typer.Option(..., "--dataset", "-d", help="Minari id (minari:<id> or alias)."),
    preferences: Path = typer.Option(..., "--preferences", "-p", help="An oppo-prefs set."),
    trials: int = typer.Option(12, help="Configurations to try (the default is one of them)."),
    steps: int = typer.Option(20_000, help="Gradient steps of a trial that is not stopped."),
    rungs: int = typer.Option(4, help="Evaluations per trial; ASHA stops the worst after each."),
    episodes: int = typer.Option(5, help="Evaluation episodes per rung."),
    seed: int = typer.Option(0, help="Seed of the models and of the search."),
    output: Path = typer.Option(Path("tune"), "--output", "-o", help="Folder for best.yaml, "
                                "trials.csv and Ray Tune's own files."),
    address: str = typer.Option(None, help="A running Ray cluster (default: $RAY_ADDRESS, "
                                "else Ray here with this machine's cores)."),
    cpus_per_trial: float = typer.Option(1.0, help="CPUs each trial asks Ray for."),
    config: Path = typer.Option(None, help="YAML of OPPOConfig fields the search starts from."),
    **overrides: Any,
) -> None:
    """Search alpha, beta, z_star_lr and learning_rate with Ray Tune and ASHA; writes the best
    configuration as a YAML that 'oppo-sb train --config' reads."""
    import os

    import yaml

    from oppo_sb.cli.tuning import SPACE, search, trials_csv
    from oppo_sb.save_util import atomic_bytes

    _check_counts(("--trials", trials, 1), ("--steps", steps, 1), ("--rungs", rungs, 1),
                  ("--episodes", episodes, 1), ("--seed", seed, 0))
    check_output(output, "-o", folder=True)
    base = _load_config(config, overrides)
    result = search(dataset, preferences, trials, steps, output, base, rungs, episodes, seed,
                    address or os.environ.get("RAY_ADDRESS"), cpus_per_trial)
    output.mkdir(parents=True, exist_ok=True)
    atomic_bytes(output / "trials.csv", trials_csv(result.trials))
    table = Table("trial", *SPACE, "score", "steps", "status")
    for row in sorted(result.trials, key=lambda r: -(r["score"] or float("-inf"))):
        table.add_row(str(row["trial"]), *(f"{row[k]:.3g}" for k in SPACE),
                      "-" if row["score"] is None else f"{row['score']:.1f}",
                      str(row["steps"] or "-"), row["status"] + (
                          f": {row['error'][:60]}" if row["error"] else ""))
    console.print(table)
    if result.best is None or result.best_score is None:
        raise OPPOError(f"no trial finished; each one's error is in {output / 'trials.csv'}")
    atomic_bytes(output / "best.yaml", yaml.safe_dump(result.best, sort_keys=False).encode())
    console.print(f"best score {result.best_score:.1f}: "
                  + ", ".join(f"{k} {result.best[k]:.3g}" for k in SPACE)
                  + f"; wrote {output / 'best.yaml'} (oppo-sb train --config "
                  f"{output / 'best.yaml'}) and {output / 'trials.csv'}")


@friendly
def import_labels(
    source: Path = typer.Argument(..., help="A Preference Transformer label folder, a "
                                  "Uni-RLHF-style .pkl / .npz label file, or an imitation "
                                  "PreferenceDataset pickle (detected by its content)."),
    dataset: str = typer.Option(..., "--dataset", "-d", help="The Minari dataset the labels "
                                "point into (global indices follow its episode order)."),
    length: int = typer.Option(None, help="Segment length of index-based labels (PT's "
                               "query_len, often 100); imitation fragments carry their own."),
    output: Path = typer.Option(..., "--output", "-o", help="Folder (or .zip) to write."),
) -> None:
    """Import human labels (Preference Transformer, Uni-RLHF, imitation) into oppo-prefs."""
    from oppo_sb.label_import import (
        from_global_indices,
        from_imitation,
        is_imitation_file,
        read_label_file,
    )
    from oppo_sb.preferences import check_set_output

    if length is not None:
        _check_counts(("--length", length, 1))
    if not source.exists():
        raise OPPOError(f"{source} does not exist")
    check_set_output(output, "-o")
    data = _dataset(dataset)
    if is_imitation_file(source):
        prefs = from_imitation(data, source)
    else:
        first, second, labels = read_label_file(source)  # a file it cannot read: say so first
        if length is None:
            raise OPPOError(f"{source} holds index-based labels: give their segment length "
                            "with --length (Preference Transformer's query_len, often 100)")
        prefs = from_global_indices(data, first, second, labels, length, origin=str(source))
    path = prefs.save(output)
    console.print(f"Wrote {len(prefs)} pairs from {source} to {path}.")



app.command("import-labels")(import_labels)
app.command("convert", hidden=True)(import_labels)  # its first name, kept for old scripts

@app.command()
@friendly
def relabel(
    dataset: str = typer.Argument(None, help="Minari id (minari:<id> or alias) to relabel."),
    dataset_option: str = _dataset_option(),
    preferences: Path = typer.Option(None, "--preferences", "-p", help="Train a reward model "
                                     "on this oppo-prefs set."),
    reward_model: Path = typer.Option(None, "--reward-model", "-m", help="Use this trained "
                                      "reward model instead of training one."),
    output_id: str = typer.Option(None, "--output-id", help="Id of the new dataset (default: "
                                  "<namespace>/<name>-rpsi-v0)."),
    save_model: Path = typer.Option(Path("reward_model.zip"), help="Where a trained reward "
                                    "model is saved."),
    steps: int = typer.Option(2000, help="Gradient steps of the reward model."),
    batch_size: int = typer.Option(64, help="Preference pairs per step."),
    hidden: str = typer.Option("256,256,256", help="Hidden layer widths."),
    learning_rate: float = typer.Option(3e-4, help="Adam learning rate."),
    scale: str = typer.Option("minmax", help="minmax ([0, 1]), standard or none."),
    seed: int = typer.Option(0, help="Seed of the weights and batches."),
    device: str = typer.Option("auto", help="cpu, cuda or auto."),
) -> None:
    """Two-step baseline: learn a Bradley-Terry reward from preferences and write a copy of
    the dataset whose rewards are the learned ones, for any offline RL library."""
    from oppo_sb.reward import SCALINGS, RewardModel, relabel_with_preferences

    source = _required_dataset(dataset, dataset_option, "relabel", "-p prefs/")
    if (preferences is None) == (reward_model is None):
        raise OPPOError("give either --preferences (train a reward model) or --reward-model "
                        "(use a trained one)")
    _check_counts(("--steps", steps, 1), ("--batch-size", batch_size, 1), ("--seed", seed, 0))
    if not np.isfinite(learning_rate) or learning_rate <= 0:
        raise OPPOError(f"--learning-rate must be a finite number > 0, got {learning_rate}")
    if scale not in SCALINGS:
        raise OPPOError(f"--scale must be one of {', '.join(SCALINGS)}, not {scale!r}")
    try:
        widths = [int(h) for h in hidden.split(",")]
    except ValueError:
        raise OPPOError(f"--hidden must be comma-separated integers, got {hidden!r}") from None
    if any(w < 1 for w in widths):
        raise OPPOError(f"--hidden widths must be >= 1, got {hidden!r}")
    if reward_model is None:
        check_output(with_zip_suffix(save_model), "--save-model")
    resolve_device(device)
    given = None if reward_model is None else RewardModel.load(reward_model, device=device)
    _, out, metrics = relabel_with_preferences(
        source, preferences, output_id, reward_model=given, save_to=save_model, scale=scale,
        hidden=widths, seed=seed, device=device, steps=steps, batch_size=batch_size,
        learning_rate=learning_rate, progress=lambda step, m: console.print(
            f"step {step}: loss {m['loss']:.3f}, batch accuracy {m['accuracy']:.1%}"))
    if given is None:
        console.print("label accuracy: " + ", ".join(
            f"{k.removesuffix('_accuracy')} {v:.1%}" for k, v in metrics.items()
            if k.endswith("accuracy")))
        console.print(f"Saved the reward model to {with_zip_suffix(save_model)}")
    rewards = np.concatenate([e.rewards for e in out.iterate_episodes()])
    console.print(f"Wrote {out.id}: {out.total_episodes} episodes, {out.total_steps} steps, "
                  f"learned reward {rewards.mean():.3f} +- {rewards.std():.3f} "
                  f"(scale={scale}).")


# -------------------------------------------------------------------------------- datasets
BUDGET = Budget()
"""The builder's defaults, shown as the defaults of ``datasets build``."""


@datasets_app.command("list")
@friendly
def datasets_list() -> None:
    """Show local Minari datasets: id, episodes, steps, return range."""
    from oppo_sb.minari_io import local_ids, local_summary

    table = Table("id", "episodes", "steps", "return min", "return max")
    for dataset_id in local_ids():
        episodes, steps, low, high = local_summary(dataset_id)
        table.add_row(dataset_id, str(episodes), str(steps), f"{low:.1f}", f"{high:.1f}")
    console.print(table)


@datasets_app.command("build")
@friendly
def datasets_build(
    target: str = typer.Argument(..., help="A task (hopper, walker2d, halfcheetah, pointgoal: "
                                 "builds medium, medium-replay, random) or an alias such as "
                                 "hopper-medium."),
    seed: int = typer.Option(0, help="Seed of the behaviour policy and rollouts."),
    algorithm: str = typer.Option(None, help="Behaviour policy: ppo or sac (SB3; default: "
                                  "the task's, sac for halfcheetah, ppo otherwise)."),
    max_train_steps: int = typer.Option(BUDGET.max_train_steps, help="Give up if the behaviour "
                                        "policy is not medium by then."),
    medium_steps: int = typer.Option(BUDGET.medium_steps, help="Steps of medium rollouts."),
    random_steps: int = typer.Option(BUDGET.random_steps, help="Steps of random rollouts."),
    expert_train_steps: int = typer.Option(0, help="Training steps after medium for expert "
                                           "data (0: no expert / medium-expert)."),
    expert_steps: int = typer.Option(BUDGET.expert_steps, help="Steps of expert rollouts."),
    eval_every: int = typer.Option(BUDGET.eval_every, help="Evaluate the policy this often."),
    checkpoint_every: int = typer.Option(BUDGET.checkpoint_every, help="Checkpoint the agent "
                                         "this often."),
    learning_starts: int = typer.Option(BUDGET.learning_starts, help="SAC only: random "
                                        "warm-up steps."),
    net_arch: str = typer.Option(",".join(map(str, BUDGET.net_arch)), help="Hidden layer "
                                 "sizes."),
    n_envs: int = typer.Option(BUDGET.n_envs, help="Training envs stepped together."),
) -> None:
    """Build D4RL-style datasets locally (an SB3 behaviour policy trained to 'medium')."""
    from oppo_sb.envs.build import Builder
    from oppo_sb.minari_io import TASKS, parse_alias

    _check_counts(("--seed", seed, 0))
    alias = parse_alias(target.removeprefix("minari:"))
    if alias is not None:
        task, kinds = alias[0], [alias[1]]
    elif target in TASKS:
        task, kinds = TASKS[target], ["medium", "medium-replay", "random"]
    else:
        raise OPPOError(f"unknown task or alias {target!r}; try one of {', '.join(TASKS)} or "
                        "hopper-medium")
    try:
        layers = tuple(int(n) for n in net_arch.split(","))
    except ValueError:
        raise OPPOError(f"--net-arch must be comma-separated integers, not {net_arch!r}") from None
    budget = Budget(max_train_steps=max_train_steps, medium_steps=medium_steps,
                    random_steps=random_steps, expert_train_steps=expert_train_steps,
                    expert_steps=expert_steps, eval_every=eval_every,
                    checkpoint_every=checkpoint_every, learning_starts=learning_starts,
                    net_arch=layers, n_envs=n_envs, algorithm=algorithm)
    builder = Builder(task, budget, seed=seed, progress=lambda m: console.print(m))
    for kind, dataset in builder.build(kinds).items():
        console.print(f"built {dataset.id}: {dataset.total_episodes} episodes, "
                      f"{dataset.total_steps} steps ({kind})")


@datasets_app.command("demos")
@friendly
def datasets_demos(
    task: str = typer.Argument(..., help="Lift or Can (robosuite)."),
    proficiency: str = typer.Option("proficient", help="proficient (one careful operator) or "
                                    "mixed (three operators of different skill)."),
    episodes: int = typer.Option(200, help="Demonstrations to record."),
    seed: int = typer.Option(0, help="Seed of the object placements and the noise."),
    dataset_id: str = typer.Option(None, "--id", help="Minari id (default: "
                                   "oppo-sb/<task>/<proficiency>-v0)."),
    checkpoint: Path = typer.Option(None, help="Save progress to this file every 10 "
                                    "demonstrations; a rerun with the same file carries on "
                                    "(same data as one run). Deleted once the dataset is "
                                    "written."),
) -> None:
    """Record scripted Lift / Can demonstrations as a Minari dataset (needs robosuite)."""
    from oppo_sb.envs.demos import record_demos

    if task not in ("Lift", "Can"):
        raise OPPOError(f"unknown manipulation task {task!r}; choose Lift or Can")
    _check_counts(("--episodes", episodes, 1), ("--seed", seed, 0))
    dataset, summary = record_demos(task, episodes, proficiency, seed, dataset_id, checkpoint)
    returns = [float(e.rewards.sum()) for e in dataset.iterate_episodes()]
    success = summary["success"]
    console.print(f"built {dataset.id}: {dataset.total_episodes} episodes, "
                  f"{dataset.total_steps} steps, success {np.mean(success):.0%}, return "
                  f"{np.mean(returns):.1f} +- {np.std(returns):.1f}")


@datasets_app.command("import-robomimic")
@friendly
def datasets_import_robomimic(
    source: Path = typer.Argument(..., help="A robomimic low-dimensional HDF5 file (Lift or "
                                  "Can)."),
    dataset_id: str = typer.Option(..., "--id", help="Minari id to write, e.g. "
                                   "oppo-sb/lift/ph-v0."),
) -> None:
    """Import robomimic demonstrations as a Minari dataset (env oppo_sb/Lift-v0 or Can-v0)."""
    from oppo_sb.envs.robomimic import import_robomimic

    if not source.is_file():
        raise OPPOError(f"{source} does not exist")
    dataset = import_robomimic(source, dataset_id)
    console.print(f"built {dataset.id}: {dataset.total_episodes} episodes, "
                  f"{dataset.total_steps} steps (env {dataset.spec.env_spec.id})")


# --------------------------------------------------------------------------------- inspect
def _numbers(n: int) -> str:
    return f"{n} number" + ("" if n == 1 else "s")


@app.command("inspect")
@friendly
def inspect_model(
    model_path: Path = typer.Argument(..., help="A model file written by train."),
    dataset: str = typer.Option(None, "--dataset", "-d",
                                help="Dataset to embed (default: the training one)."),
    segments: int = typer.Option(1000, help="Dataset windows to embed."),
    plot: Path = typer.Option(None, help="Save a PCA picture of the embeddings here (PNG)."),
    seed: int = typer.Option(0, help="Seed of the window sampling."),
    preferences: Path = typer.Option(
        None, "--preferences", "-p",
        help="Labelled pairs to order by distance to z* (held-out labels show whether the "
             "model learned the labels or memorised them)."),
) -> None:
    """Print a model's config, where z* sits among dataset segment embeddings, how much the
    policy reads z and, with --preferences, how well z* orders those pairs."""
    from oppo_sb import OPPO

    _check_counts(("--segments", segments, 2), ("--seed", seed, 0))
    if plot is not None:
        check_output(plot, "--plot")
    model = OPPO.load(model_path, device="cpu")
    # Titles as plain lines: a table title wraps to the (narrow) table's width.
    console.print(f"{model_path}: {model.num_timesteps} steps, dataset {model.dataset_id}, "
                  f"env {model.env_id}")
    table = Table("field", "value")
    for key, value in model.config.to_dict().items():
        table.add_row(key, str(value))
    console.print(table)
    obs_dim = model.observation_space.shape[0]
    seen = f"{model.env_observation_space}, read flattened to {_numbers(obs_dim)}" \
        if model.env_observation_space is not None else _numbers(obs_dim)
    console.print(f"observations: {seen}; actions: {_numbers(model.action_space.shape[0])}")
    spec = dataset or model.dataset_id
    if spec is None:
        return
    from oppo_sb.analysis import context_use, plot_z_space, z_space

    data = _dataset(spec)
    space = z_space(model, data, segments, seed)
    q = np.quantile(space.distance, [0, 0.25, 0.5, 0.75, 1])
    console.print(f"distance from z* to {segments} dataset windows:")
    stats = Table("min", "25%", "median", "75%", "max", "z* percentile")
    stats.add_row(*(f"{v:.3f}" for v in q), f"{space.percentile:.0f}")
    console.print(stats)
    console.print("z* percentile: share of windows whose mean distance to the other windows "
                  "is below z*'s (low: z* is central, high: z* lies outside the data).")
    console.print(f"mean window return: nearest 10% to z* {space.near_return():.2f}, all "
                  f"{space.returns.mean():.2f}")
    use = context_use(model, data, segments, seed)
    console.print(f"action error (MSE) on {segments} windows: own z {use.own:.4f}, another "
                  f"window's of the same episode {use.episode:.4f}, a random window's "
                  f"{use.shuffled:.4f}, deployed context {use.deployed:.4f} (action "
                  f"variance {use.action_variance:.4f}); the further own is below a random "
                  "window's, the more the policy reads z, and the nearer the same episode's "
                  "is to own, the more z says what the episode is like rather than what "
                  "this window's actions were.")
    if preferences is not None:
        from oppo_sb.analysis import preference_ordering
        from oppo_sb.preferences import PreferenceSet

        order = preference_ordering(model, data, PreferenceSet.load(preferences))
        console.print(f"Preferred segment nearer z*: "
                      f"{_ordered(order, f'pairs in {preferences}')}; |z*| "
                      f"{order.z_star_norm:.2f} against the segments' mean |z| "
                      f"{order.z_norm:.2f}.")
    if plot is not None:
        plot_z_space(space, plot)
        console.print(f"saved {plot}")


def main() -> None:
    """Entry point of the ``oppo-sb`` script: usage errors too end in one line and exit 2."""
    from typer.exceptions import TyperException

    try:
        code = app(prog_name="oppo-sb", standalone_mode=False)
    except TyperException as exc:  # usage errors; a bare group or command asks for its help
        ctx = getattr(exc, "ctx", None)
        if type(exc).__name__ == "NoArgsIsHelpError" and ctx is not None:
            typer.echo(ctx.get_help())
            sys.exit(0)
        commands = {c.name or (c.callback.__name__ if c.callback else "")
                    for c in app.registered_commands}
        commands |= {g.name for g in app.registered_groups if g.name}
        words = [a for a in sys.argv[1:] if not a.startswith("-")]
        hint = f"see 'oppo-sb {words[0]} --help'" if words and words[0] in commands \
            else "see 'oppo-sb --help'"
        message = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        typer.echo(f"error: {message} ({hint})", err=True)
        sys.exit(getattr(exc, "exit_code", 2))
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
