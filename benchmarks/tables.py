"""Turn benchmarks/results.jsonl into the tables of benchmarks/RESULTS.md.

Cells are the mean +- standard deviation over seeds of the normalised score (D4RL's 0-100
scale with the dataset's reference returns); ``(n=k)`` marks cells with fewer than 3 seeds
and ``-`` runs not done yet.
"""

from __future__ import annotations

import functools
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_LABELS = 1000
CONFIGS = Path(__file__).resolve().parent / "configs"
MAIN_RESULTS = "benchmarks/results.jsonl"
COMPARISON = ("oppo", "iql+r", "iql+rpsi", "dt+r", "bc")
PUBLISHED = {
    # Normalised scores on D4RL's -v2 data, as published: OPPO (Kang et al. 2023, Table 3),
    # IQL (Kostrikov et al. 2022, Table 1), DT and BC (Chen et al. 2021 / Kostrikov et al.).
    "hopper-medium": {"oppo": 86.3, "iql+r": 66.3, "dt+r": 67.6, "bc": 52.9},
    "hopper-medium-replay": {"oppo": 88.9, "iql+r": 94.7, "dt+r": 82.7, "bc": 18.1},
}
NAMES = {"oppo": "OPPO", "oppo-a": "OPPO-a", "iql+r": "IQL+r", "iql+rpsi": "IQL+r_psi",
         "dt+r": "DT+r", "bc": "BC", "oppo@z_high": "OPPO at z_high",
         "oppo@z_low": "OPPO at z_low", "oppo@z_high_traj": "OPPO at z_high (trajectory)",
         "oppo@z_low_traj": "OPPO at z_low (trajectory)"}


@functools.cache
def dataset_config(dataset: str) -> dict[str, Any]:
    """The fields of benchmarks/configs/<dataset>.yaml ({} for a dataset without one)."""
    from oppo_sb.config import read_yaml_fields

    path = CONFIGS / f"{dataset}.yaml"
    return read_yaml_fields(path) if path.exists() else {}


def variant_values(variant: str) -> dict[str, Any]:
    """A harness variant, ``k=v[,k=v]`` with each value read as YAML, as a mapping."""
    import yaml

    return {key: yaml.safe_load(value)
            for key, value in (item.split("=", 1) for item in variant.split(",") if item)}


def canonical_variant(dataset: str, variant: str) -> str:
    """``variant`` without the assignments that restate the dataset's benchmark config
    (``alpha=0.5`` on a dataset whose YAML says 0.5), so such a run counts as the default."""
    config = dataset_config(dataset)

    def restated(item: str) -> bool:
        ((key, value),) = variant_values(item).items()
        return key in config and config[key] == value

    return ",".join(item for item in variant.split(",") if item and not restated(item))


def shown_variant(row: dict[str, Any]) -> str:
    """The row's variant as the tables group it: its config changes and, where the teacher
    scored more steps than the segment (``--horizon``), ``horizon=H``, so runs that differ
    only in their labels' teacher never share a cell."""
    variant = canonical_variant(row["dataset"], row["variant"])
    horizon = _other_horizon(row)
    return ",".join(v for v in (variant, f"horizon={horizon}") if v) if horizon else variant


def _other_horizon(row: dict[str, Any]) -> int | None:
    """The teacher's horizon where it is not the segment length (rows older than the field
    have none)."""
    horizon = row.get("horizon")
    return horizon if horizon and horizon != row.get("segment_len") else None


def config_part(variant: str) -> str:
    """A shown variant without its ``horizon=H`` (which :func:`shown_variant` added)."""
    return ",".join(v for v in variant.split(",") if v and not v.startswith("horizon="))


def label_set_name(labels: int | None, horizon: int | None, variant: str) -> str:
    """A label set as the summary and AIM.md name it: "N labels, H-step teacher; OPPO v",
    each part only where given."""
    counted = [f"{labels} labels"] * bool(labels) + [f"{horizon}-step teacher"] * bool(horizon)
    return "; ".join([", ".join(counted)] * bool(counted) + [f"OPPO {variant}"] * bool(variant))


def teacher(row: dict[str, Any]) -> int:
    """How many steps from a segment's start the row's labels scored (rows older than the
    ``segment_len`` field were labelled with the harness's 20-step segments)."""
    return _other_horizon(row) or row.get("segment_len", 20)


def other_label_sets(rows: Iterable[dict[str, Any]]) -> list[tuple[str, int, int, str]]:
    """Table (a')'s keys: each (dataset, labels, teacher's horizon, OPPO's config) that OPPO
    ran on labels other than the default ones (another count or another teacher)."""
    return sorted({(r["dataset"], r["labels"], teacher(r), config_part(r["variant"]))
                   for r in rows if r["method"] == "oppo"
                   and (r["labels"] != DEFAULT_LABELS or _other_horizon(r))})


def on_label_set(rows: Iterable[dict[str, Any]], dataset: str, labels: int, horizon: int,
                 config: str) -> list[dict[str, Any]]:
    """The rows of ``dataset`` on those labels (``labels`` pairs from the ``horizon``-step
    teacher): IQL+r_psi's whatever its variant, every other method's in OPPO's ``config``."""
    return [r for r in select(rows, dataset=dataset, labels=labels) if teacher(r) == horizon
            and (r["method"] == "iql+rpsi" or config_part(r["variant"]) == config)]


def cell(rows: Sequence[dict[str, Any]]) -> str:
    scores = [r["normalized"] for r in rows if r.get("normalized") is not None]
    if not scores:
        return "-"
    seeds = len({r["seed"] for r in rows})
    text = f"{np.mean(scores):.1f} +- {np.std(scores):.1f}" if len(scores) > 1 \
        else f"{scores[0]:.1f}"
    return text + (f" (n={seeds})" if seeds < 3 else "")


def markdown(header: Sequence[str], body: Iterable[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return lines


def select(rows: Iterable[dict[str, Any]], **where: Any) -> list[dict[str, Any]]:
    return [r for r in rows if all(r.get(k) == v for k, v in where.items())]


def commands(rows: Iterable[dict[str, Any]]) -> list[str]:
    seen: dict[str, None] = {}
    for r in rows:
        seen.setdefault(r["command"], None)
    return [f"    {c}" for c in seen]


ORDERING_TITLE = "(i) Do the learned preferences order pairs no run trained on?"


def ordering_table(ordered: Sequence[dict[str, Any]]) -> tuple[list[str], list[list[str]]]:
    """Header and body of table (i) from the ``prefs`` rows: per dataset, method, labels and
    variant, the share of fresh pairs and of the run's own labels it orders."""
    keys = sorted({(r["dataset"], r["of"], r["labels"], r["variant"]) for r in ordered},
                  key=lambda k: (k[0], COMPARISON.index(k[1]) if k[1] in COMPARISON else 9,
                                 k[1], k[2], k[3]))
    body = []
    for d, m, n, v in keys:
        group = select(ordered, dataset=d, of=m, labels=n, variant=v)

        def percent(field: str, group: list[dict[str, Any]] = group) -> str:
            values = [100 * r[field] for r in group if field in r]
            if not values:
                return "-"
            return f"{np.mean(values):.1f}" + (f" +- {np.std(values):.1f}"
                                               if len(values) > 1 else "")

        norms = [r["z_star_norm"] / r["z_norm"] for r in group if "z_star_norm" in r]
        body.append([d, NAMES.get(m, m), str(n), v or "-", percent("accuracy"),
                     percent("train_accuracy"), f"{np.mean(norms):.2f}" if norms else "-",
                     str(len(group))])
    return (["dataset", "method", "labels", "variant", "fresh pairs (%)", "its own labels (%)",
             "norm of z* / mean norm of z", "seeds"], body)


def ordering_note(ordered: Sequence[dict[str, Any]]) -> str:
    pairs = sorted({r["pairs"] for r in ordered})
    return (f"Share of {'/'.join(map(str, pairs))} fresh scripted pairs (the same pairs for "
            "every run on a dataset, drawn with a seed no run trains on) whose preferred "
            "segment OPPO places nearer to z*, or IQL+r_psi's reward model gives the higher "
            "return; beside it, the same share on the run's own label set (both methods "
            "train on 90% of it and hold out a tenth; a large gap: the labels were "
            "memorised, not generalised). The norm ratio: z*'s norm "
            "over the mean norm of those segments' embeddings (1 would put z* among them).")


def budget_section(rows: list[dict[str, Any]], steps: int, preset: str,
                   results: str = "") -> list[str]:
    # OPPO's precision (rows before the field: fp32), named where it is not fp32 alone
    computed = sorted({r.get("precision", "fp32") for r in rows
                       if r["method"].split("@")[0] in ("oppo", "oppo-a")})
    named = f", OPPO in {' and '.join(computed)}" if computed not in ([], ["fp32"]) else ""
    out = [f"## Budget: {steps} gradient steps, `{preset}` preset{named}", ""]
    datasets = sorted({r["dataset"] for r in rows})
    base = [r for r in rows if r["variant"] == "" and r["labels"] == DEFAULT_LABELS]

    def block(title: str, header: Sequence[str], body: list[list[str]], used: list[dict[str, Any]],
              note: str = "") -> None:
        out.extend([f"### {title}", ""])
        if note:
            out.extend([note, ""])
        out.extend(markdown(header, body))
        out.append("")
        if used:
            out.extend(["Reproduce (each row's own command is in the results file):", "",
                        f"    {reproduce(used, results)}", ""])

    used = [r for r in base if r["method"] in COMPARISON]
    block("(a) OPPO against offline RL on true rewards and the two-step pipeline",
          ["dataset", *(NAMES[m] for m in COMPARISON)],
          [[d, *(cell(select(used, dataset=d, method=m)) for m in COMPARISON)]
           for d in datasets]
          + [[f"{d} (published, D4RL)", *(f"{PUBLISHED[d][m]}" if m in PUBLISHED.get(d, {})
                                          else "" for m in COMPARISON)]
             for d in datasets if d in PUBLISHED],
          used, f"{DEFAULT_LABELS} scripted labels; IQL+r_psi runs IQL on the dataset "
          "relabelled by a Bradley-Terry reward model fitted to the same labels.")
    used = [r for r in rows if r["method"] in ("oppo", "iql+rpsi")
            and (r["labels"] != DEFAULT_LABELS or _other_horizon(r))]
    if used:
        labelled = set(other_label_sets(used))
        # A label set only IQL+r_psi ran gets a row of its own; otherwise it shares OPPO's.
        label_sets = {(r["dataset"], r["labels"], teacher(r)) for r in used}
        label_keys = sorted(labelled | {(*label_set, "") for label_set in
                                        label_sets - {key[:3] for key in labelled}})

        block("(a') OPPO against the two-step pipeline on other label sets",
              ["dataset", "labels", "teacher's horizon", "OPPO's variant", "OPPO",
               "IQL+r_psi"],
              [[d, str(n), str(h), v or "-",
                *(cell(select(on_label_set(used, d, n, h, v), method=m))
                  for m in ("oppo", "iql+rpsi"))] for d, n, h, v in label_keys],
              used, "Both methods on the same scripted labels, other than table (a)'s "
              f"{DEFAULT_LABELS} scored by each segment's own return: the teacher's horizon is "
              "how many steps from a segment's start its score sums (the public code's "
              "teacher: 200).")
    extremes = ("", "@z_high", "@z_low", "@z_high_traj", "@z_low_traj")
    used = [r for r in rows if r["method"] in {"oppo" + c for c in extremes}]
    extreme_keys = sorted({(r["dataset"], r["labels"], r["variant"]) for r in used
                           if r["method"] != "oppo" and r["method"].startswith("oppo@z_")})
    if extreme_keys:  # none where no run measured z_high / z_low (a baseline alone, ...)
        block("(b) The policy under z*, z_high and z_low: the best and worst segment, and the "
              "best and worst trajectory",
              ["dataset", "labels", "variant", "z*", "z_high (segment)", "z_low (segment)",
               "z_high (trajectory)", "z_low (trajectory)"],
              [[d, str(n), v or "-", *(cell(select(used, dataset=d, labels=n, variant=v,
                                                    method="oppo" + c)) for c in extremes)]
               for d, n, v in extreme_keys],
              [r for r in used if (r["dataset"], r["labels"], r["variant"]) in extreme_keys],
              "Segments are K steps (the policy's context length); a trajectory is a whole "
              "episode, read by the encoder in one pass (the paper's z_high / z_low).")
    used = [r for r in base if r["method"] in ("oppo", "oppo-a")]
    # (c) to (e) compare within a budget: where it has no OPPO-a row, one label count or no
    # variant, there is nothing to compare and the table is left out.
    if any(r["method"] == "oppo-a" for r in used):
        block("(c) OPPO against OPPO-a (no preference gradient into the encoder, alpha = 0)",
              ["dataset", "OPPO", "OPPO-a"],
              [[d, *(cell(select(used, dataset=d, method=m)) for m in ("oppo", "oppo-a"))]
               for d in datasets], used)
    oppo = [r for r in rows if r["method"] == "oppo" and r["variant"] == ""]
    counts = sorted({r["labels"] for r in oppo})
    if len(counts) > 1:
        block("(d) Number of labels", ["dataset", *(f"{n} labels" for n in counts)],
              [[d, *(cell(select(oppo, dataset=d, labels=n)) for n in counts)]
               for d in datasets], oppo)
    # The columns are the variants of the runs the cells read: a baseline's or another label
    # count's variant (IQL+r_psi on horizon-200 labels) would only add a column of dashes.
    tuned = [r for r in rows if r["method"] == "oppo" and r["labels"] == DEFAULT_LABELS]
    variants = ["", *sorted({r["variant"] for r in tuned if r["variant"]})]
    if len(variants) > 1:
        block("(e) Hyperparameters: the appendix (the dataset's YAML: alpha 0.5, z_dim 16; "
              "halfcheetah z_dim 8 from 2026-12-16, 16 before) against the public code's values",
              ["dataset", *(v or "appendix (YAML)" for v in variants)],
              [[d, *(cell(select(tuned, dataset=d, variant=v)) for v in variants)]
               for d in datasets], tuned)
    used = [r for r in rows if "context_use" in r and r["method"] in ("oppo", "oppo-a")]
    if used:
        keys = sorted({(r["dataset"], r["method"], r["labels"], r["variant"]) for r in used})
        block("(f) Does the policy read its context? Action error on 1000 dataset windows",
              ["dataset", "method", "labels", "variant", "own z", "same-episode z",
               "shuffled z", "deployed z*", "action variance", "seeds"],
              [[d, NAMES[m], str(n), v or "-",
                *(context_mean(group, f) for f in ("own", "episode", "shuffled", "deployed",
                                                   "action_variance")),
                str(len(group))]
               for d, m, n, v in keys
               for group in [select(used, dataset=d, method=m, labels=n, variant=v)]],
              used, "MSE per action dimension of the final policy (dropout off) reconstructing "
              "each window's actions from its own embedding (the training condition), from "
              "another window's of the same episode (sharing no step with it where the "
              "episode allows), from a shuffled window's, and from the deployment context z*, "
              "averaged over seeds. Own close to shuffled means the actions barely depend on "
              "z, so no context can steer the policy; same-episode close to own means z "
              "carries what the episode is like (a context chosen once can supply that), "
              "close to shuffled that it carries what this window's own actions were (no "
              "context fixed for a whole episode can); z* well above shuffled means z* lies "
              "where the policy saw no embedding.")
    deployed = [r for r in rows if r["method"].split("@")[-1] in ("z*-rescaled", "z-nearest")]
    if deployed:
        keys = sorted({(r["dataset"], r["method"].split("@")[0], r["labels"], r["variant"])
                       for r in deployed})
        contexts = ("", "@z*-rescaled", "@z-nearest")
        block("(g) Where to deploy: z*, z* rescaled to the embeddings' norm, the nearest "
              "embedding", ["dataset", "method", "labels", "variant", "z*", "z* rescaled",
                            "nearest embedding"],
              [[d, NAMES[m], str(n), v or "-",
                *(cell(select(rows, dataset=d, method=m + c, labels=n, variant=v))
                  for c in contexts)] for d, m, n, v in keys],
              deployed, "The final policy of each run under three contexts: z* as learned, "
              "z* scaled to the mean norm of 1000 dataset windows' embeddings (the size of "
              "context the policy was trained on), and the dataset embedding nearest to z*. "
              "Rows made after training by `python benchmarks/harness.py deploy` carry its "
              "command.")
    tracked = [r for r in rows if r.get("best_eval") and r["method"] != "zspace"]
    if tracked:
        block("(h) Final policy against the best evaluation seen during training",
              ["dataset", "method", "labels", "variant", "seed", "final", "best (step)",
               "mean evaluation, first half / second half",
               "action error own / same-episode / shuffled z, first checkpoint -> final"],
              [[r["dataset"], NAMES.get(r["method"], r["method"]), str(r["labels"]),
                r["variant"] or "-", str(r["seed"]), f"{r['normalized']:.1f}",
                f"{r['best_eval']['normalized']:.1f} ({r['best_eval']['step']})",
                curve_halves(r), context_drift(r)] for r in tracked], tracked,
              "Runs with `--track-best` evaluate every checkpoint; the best of those noisy "
              "evaluations is optimistic (the public code reports it), the final policy is "
              "what the other tables show. The mean-evaluation column averages the "
              "checkpoint evaluations of the run's first and second half of steps (the final "
              "one included), so a decline after an early best is told from one lucky "
              "evaluation (rows made before runs kept every evaluation show -). The last "
              "column gives table (f)'s errors at the first checkpoint that measured them "
              "(its step in brackets) and at the final one: what the policy learns to read "
              "in z as training goes on (rows made before runs kept them show -).")
    ordered = [r for r in rows if r["method"] == "prefs"]
    if ordered:
        block(ORDERING_TITLE, *ordering_table(ordered), ordered, ordering_note(ordered))
    spaces = [r for r in rows if r["method"] == "zspace"]
    if spaces:
        out.extend(["### z-space: where z* sits among 1000 dataset windows (seed 0)", "",
                    "The percentile is the share of windows whose mean distance to the other "
                    "windows is below z*'s; the returns are of 20-step windows.", ""])
        out.extend(markdown(
            ["dataset", "labels", "z* percentile", "return nearest 10% to z*", "mean return",
             "picture"],
            [[r["dataset"], str(r["labels"]), f"{r['percentile']:.0f}",
              f"{r['near_return']:.1f}", f"{r['mean_window_return']:.1f}",
              f"[png]({r['figure']})" if r.get("figure") else "-"] for r in spaces]))
        out.append("")
    return out


def curve_halves(row: dict[str, Any]) -> str:
    """Mean of a run's checkpoint evaluations over its first and second half of steps."""
    curve = row.get("eval_curve")
    if not curve:
        return "-"
    half = row["steps"] / 2
    first = [v for step, v in curve if step <= half]
    second = [v for step, v in curve if step > half]
    if not first or not second:
        return "-"
    return f"{sum(first) / len(first):.1f} / {sum(second) / len(second):.1f}"


def context_mean(group: Sequence[dict[str, Any]], figure: str, digits: int = 4) -> str:
    """A ``context_use`` figure's mean over the seeds of ``group``; over the seeds that
    measured it, counted, where only some did (rows made before the figure, or before
    ``context_use``, existed lack it), and - where none did."""
    have = [r["context_use"][figure] for r in group if figure in r.get("context_use", {})]
    if not have:
        return "-"
    return f"{np.mean(have):.{digits}f}" + (f" (n={len(have)})" if len(have) < len(group)
                                            else "")


def context_drift(row: dict[str, Any]) -> str:
    """Table (f)'s own / same-episode / shuffled errors at a run's first checkpoint that
    measured them and at its last (``context_curve``)."""
    curve = row.get("context_curve")
    if not curve:
        return "-"
    (step, *first), (_, *last) = curve[0], curve[-1]
    return " -> ".join(" / ".join(f"{v:.3f}" for v in errors) for errors in (first, last)) \
        + f" (from {step})"


MANIPULATION_CONTEXTS = ("", "@z_high", "@z_low", "@z_high_traj", "@z_low_traj",
                         "@z*-rescaled", "@z-nearest")


def context_table(runs: Sequence[dict[str, Any]], contexts: Sequence[dict[str, Any]]
                  ) -> tuple[list[str], list[list[str]]]:
    """Header and body of the manipulation section's context table: per dataset, method,
    budget, labels and variant, the return (and success) under each context and the action
    errors of table (f), averaged over seeds."""
    keys = sorted({(r["dataset"], r["method"], r["steps"], r["labels"], r["variant"])
                   for r in runs})

    def outcome(group: list[dict[str, Any]]) -> str:
        if not group:
            return "-"
        rates = [r["success_rate"] for r in group if r.get("success_rate") is not None]
        text = f"{np.mean([r['score'] for r in group]):.1f}"
        if not rates:
            return text
        some = f", n={len(rates)}" if len(rates) < len(group) else ""  # older rows lack it
        return text + f" ({100 * np.mean(rates):.0f}%{some})"

    body = []
    for d, m, steps, n, v in keys:
        where = {"dataset": d, "steps": steps, "labels": n, "variant": v}
        group = select(runs, method=m, **where)
        errors = " / ".join(context_mean(group, f, digits=3)
                            for f in ("own", "episode", "shuffled", "deployed")) \
            if any("context_use" in r for r in group) else "-"
        body.append([d, NAMES[m], str(steps), str(n), v or "-", str(len(group)),
                     *(outcome(group if not c else select(contexts, method=m + c, **where))
                       for c in MANIPULATION_CONTEXTS), errors])
    return (["dataset", "method", "steps", "labels", "variant", "seeds", "z*",
             "z_high (segment)", "z_low (segment)", "z_high (trajectory)",
             "z_low (trajectory)", "z* rescaled", "nearest embedding",
             "action error own / same-episode / shuffled / z*"], body)


def manipulation_section(rows: list[dict[str, Any]],
                         ordered: Sequence[dict[str, Any]] = (),
                         contexts: Sequence[dict[str, Any]] = ()) -> list[str]:
    """Success rates on the robosuite tasks (no D4RL-style normalisation exists there), the
    OPPO runs under other contexts (``contexts``: their ``<method>@<context>`` rows) and,
    from ``ordered`` (their ``prefs`` rows), how well the learned preferences order pairs."""
    out = ["## Manipulation: success rate of the final policy (OPPO under z*)", ""]

    def key(r: dict[str, Any]) -> tuple[Any, ...]:
        return (r["dataset"], r["steps"], r["preset"], r["labels"],
                COMPARISON.index(r["method"]) if r["method"] in COMPARISON else 9, r["method"])

    body = []
    for k in sorted({key(r) for r in rows}):
        group = [r for r in rows if key(r) == k]
        rates = [r["success_rate"] for r in group]
        episodes = sorted({len(r["returns"]) for r in group if "returns" in r})
        body.append([k[0], NAMES.get(k[5], k[5]), str(k[1]), k[2], str(k[3]),
                     f"{100 * np.mean(rates):.0f}%" + (f" +- {100 * np.std(rates):.0f}"
                                                       if len(rates) > 1 else ""),
                     str(len(rates)), "/".join(map(str, episodes)) or "-",
                     f"{np.mean([r['score'] for r in group]):.1f}"])
    out.extend(markdown(["dataset", "method", "steps", "preset", "labels", "success", "seeds",
                         "episodes", "return"], body))
    out.extend(["", "Produced by:", "", *commands(rows), ""])
    runs = [r for r in rows if r["method"] in ("oppo", "oppo-a")]
    if runs:
        out.extend(["### The OPPO policies under other contexts, and whether they read z", "",
                    "Mean return (success rate where the env reported one) of each final "
                    "policy under z* (the episodes of the table above), the best and worst "
                    "segment's and trajectory's embeddings (table b), z* rescaled and the "
                    "nearest embedding (table g; 10 episodes each), then table (f)'s action "
                    "errors.",
                    "", *markdown(*context_table(runs, contexts)), ""])
    if ordered:
        out.extend([f"### {ORDERING_TITLE}", "", ordering_note(ordered), "",
                    *markdown(*ordering_table(ordered)), "",
                    "Produced by:", "", *commands(ordered), ""])
    return out


CLAIMS = (
    # (paper claim, higher side, lower side, strict); each compared dataset by dataset.
    ("Table 2: z* >= z_high", "oppo", "oppo@z_high", False),
    ("Table 2: z_high > z_low", "oppo@z_high", "oppo@z_low", True),
    ("Table 2: z_high > z_low (trajectories)", "oppo@z_high_traj", "oppo@z_low_traj", True),
    ("Table 3: OPPO >= DT+r", "oppo", "dt+r", False),
    ("Table 3: OPPO >= IQL+r_psi", "oppo", "iql+rpsi", False),
    ("Table 4: OPPO > OPPO-a", "oppo", "oppo-a", True),
)


def verdict(high: Sequence[dict[str, Any]], low: Sequence[dict[str, Any]]) -> str:
    """``holds`` when the high side's mean +- std lies wholly above the low side's, ``does
    not hold`` when wholly below, else ``not settled`` (spreads overlap, or under 2 seeds)."""
    a = [r["normalized"] for r in high if r.get("normalized") is not None]
    b = [r["normalized"] for r in low if r.get("normalized") is not None]
    if min(len(a), len(b)) < 2:
        return "not settled (under 2 seeds)"
    if np.mean(a) - np.std(a) > np.mean(b) + np.std(b):
        return "holds"
    if np.mean(a) + np.std(a) < np.mean(b) - np.std(b):
        return "does not hold"
    return "not settled (seed spreads overlap)"


def alpha_of(row: dict[str, Any]) -> float | None:
    """The triplet weight of an OPPO row whose config differs from its dataset's YAML in
    alpha alone (None for any other variant)."""
    values = variant_values(config_part(row["variant"]))
    if _other_horizon(row) or set(values) - {"alpha"}:
        return None
    return float(values.get("alpha", dataset_config(row["dataset"]).get("alpha", 0.1)))


def alpha_rows(oppo: list[dict[str, Any]], dataset: str) -> list[list[str]]:
    """The summary's row on the default alpha: at the longest budget where two or more
    alphas were run, the one with the highest mean, settled where its spread lies wholly
    above every other alpha's."""
    by_budget: dict[tuple[int, str], dict[float, list[dict[str, Any]]]] = defaultdict(
        lambda: defaultdict(list))
    for r in oppo:
        if (alpha := alpha_of(r)) is not None and r.get("normalized") is not None:
            by_budget[(r["steps"], r["preset"])][alpha].append(r)
    compared = [b for b, runs in by_budget.items() if len(runs) > 1]
    if not compared:
        return []
    steps, preset = max(compared)
    runs = by_budget[(steps, preset)]
    lead = max(runs, key=lambda a: np.mean([r["normalized"] for r in runs[a]]))
    verdicts = {verdict(runs[lead], runs[a]) for a in runs if a != lead}
    # the leader has the highest mean, so against each other alpha it holds or is not settled
    if verdicts == {"holds"}:
        text = f"{lead:g} leads"
    else:
        why = "under 2 seeds" if "not settled (under 2 seeds)" in verdicts \
            else "seed spreads overlap"
        text = f"not settled ({lead:g} leads; {why})"
    return [["alpha (the triplet weight): the best of " + ", ".join(f"{a:g}" for a in sorted(runs)),
             dataset, f"{steps}, {preset}", text,
             "; ".join(f"{a:g}: {cell(runs[a])}" for a in sorted(runs))]]


def summary_section(rows: list[dict[str, Any]]) -> list[str]:
    """Each paper claim, dataset by dataset, at the longest budget where both of its sides
    were measured (default config; default labels but in the label claim) and, where that
    budget has a single seed, also at the longest one with at least two seeds on each side."""
    plain = [r for r in rows if r["variant"] == ""]
    datasets = sorted({r["dataset"] for r in plain})
    body = []

    def add(claim: str, d: str, high: list[dict[str, Any]], low: list[dict[str, Any]]) -> None:
        sides = {b: [select(side, steps=b[0], preset=b[1]) for side in (high, low)]
                 for b in sorted({(r["steps"], r["preset"]) for r in high + low})}
        measured = [b for b, (a, c) in sides.items() if a and c]
        seeded = [b for b in measured
                  if min(len({r["seed"] for r in side}) for side in sides[b]) >= 2]
        for steps, preset in dict.fromkeys(measured[-1:] + seeded[-1:]):
            a, b = sides[(steps, preset)]
            body.append([claim, d, f"{steps}, {preset}", verdict(a, b),
                         f"{cell(a)} against {cell(b)}"])

    label_sets = other_label_sets(rows)  # table (a')'s: OPPO in any config
    for claim, high, low, _ in CLAIMS:
        for d in datasets:
            add(claim, d, select(plain, dataset=d, method=high, labels=DEFAULT_LABELS),
                select(plain, dataset=d, method=low, labels=DEFAULT_LABELS))
        for d, n, h, v in label_sets if (high, low) == ("oppo", "iql+rpsi") else ():
            same = on_label_set(rows, d, n, h, v)
            add(f"{claim} ({label_set_name(n, h, v)})", d, select(same, method="oppo"),
                select(same, method="iql+rpsi"))
    for d in sorted({r["dataset"] for r in rows}):  # Table 6: labels, all else the same
        groups: dict[tuple[int, str], list[dict[str, Any]]] = defaultdict(list)
        for r in select(rows, dataset=d, method="oppo"):
            groups[(_other_horizon(r) or 0, config_part(r["variant"]))].append(r)
        for (h, v), same in sorted(groups.items()):
            counts = sorted({r["labels"] for r in same})
            if len(counts) > 1:
                named = label_set_name(None, h, v)
                add(f"Table 6: {counts[-1]} labels > {counts[0]}"
                    + (f" ({named})" if named else ""), d,
                    select(same, labels=counts[-1]), select(same, labels=counts[0]))
    for d in datasets:
        body.extend(alpha_rows([r for r in rows if r["dataset"] == d and r["method"] == "oppo"
                                and r["labels"] == DEFAULT_LABELS], d))
    out = ["## Summary: the paper's claims", "",
           "Each claim at the longest budget (gradient steps, preset) where both of its sides "
           "were measured and, where that budget has one seed, also at the longest budget with "
           "two or more; cells as in the tables below (mean +- std over seeds). A claim "
           "holds where the first cell's spread lies wholly above the second's, does not "
           "hold where wholly below, and is not settled otherwise. A run whose variant only "
           "restates its dataset's config (`--variant alpha=0.5` where the YAML says 0.5) "
           "counts as the default config; OPPO >= IQL+r_psi is also read on each other label "
           "set of table (a'), both methods on those labels and OPPO in the config its row "
           "names, and Table 6 compares label counts only between OPPO runs of one config "
           "labelled by one teacher. The paper trains 1e5 "
           "gradient steps at the `paper` size; a verdict here is about the budget in its "
           "row, not the paper's.", ""]
    if not body:
        return [*out, "No claim has both of its sides measured yet.", ""]
    return [*out, *markdown(["claim", "dataset", "budget", "verdict", "cells"], body), ""]


def reproduce(rows: Sequence[dict[str, Any]], results: str = "") -> str:
    """One harness command that reruns (or completes) every run behind ``rows`` (into the
    results file ``results`` unless it is the main one)."""
    methods = sorted({"oppo" if r["method"] == "zspace" else r.get("of") or
                      r["method"].split("@")[0] for r in rows})
    parts = ["python benchmarks/harness.py run",
             "--datasets " + ",".join(sorted({r["dataset"] for r in rows})),
             "--methods " + ",".join(methods),
             "--seeds " + ",".join(map(str, sorted({r["seed"] for r in rows}))),
             "--steps " + ",".join(map(str, sorted({r["steps"] for r in rows}))),
             "--preset " + ",".join(sorted({r["preset"] for r in rows}))]
    labels = sorted({r["labels"] for r in rows})
    if labels != [DEFAULT_LABELS]:
        parts.append("--labels " + ",".join(map(str, labels)))
    parts += [f"--variant {v}" for v in sorted({config_part(r["variant"]) for r in rows}) if v]
    horizons = sorted({h for r in rows if (h := _other_horizon(r))})
    if horizons:
        parts.append("--horizon " + ",".join(map(str, horizons)))
    if results and results != MAIN_RESULTS:
        parts.append(f"--results {results}")
    return " ".join(parts)


def run_of(row: dict[str, Any], method: str) -> tuple[Any, ...]:
    """What names a run: ``method`` (the row's own, or ``of`` in a row measured after the
    run) and the fields the harness keys runs by, older rows' defaults filled in. The one
    definition of a run's identity: the harness's ``RunSpec.key`` is this of the spec."""
    return (method, *(row.get(f) for f in ("dataset", "seed", "steps", "labels")),
            row.get("variant", ""), row.get("preset", "cpu"), row.get("segment_len", 20),
            teacher(row))


def with_later_measurements(rows: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows with each ``context`` row (a figure of ``context_use`` measured after its
    run, from the run's saved model, by ``harness.py deploy``) folded into its run's row: the
    run's own figures stay, the later ones fill in what it lacks."""
    rows = list(rows)
    later = {run_of(r, r["of"]): r["context_use"] for r in rows if r["method"] == "context"}
    merged = []
    for r in rows:
        if r["method"] == "context":
            continue
        extra = later.get(run_of(r, r["method"]))
        if extra is not None and "context_use" in r:
            r = {**r, "context_use": {**extra, **r["context_use"]}}
        merged.append(r)
    return merged


def write_tables(rows: list[dict[str, Any]], path: Path,
                 command: str = "python benchmarks/harness.py table",
                 source: str = "benchmarks/results.jsonl") -> None:
    groups: dict[tuple[int, str], list[dict[str, Any]]] = defaultdict(list)
    rows = [{**r, "variant": shown_variant(r)} for r in with_later_measurements(rows)]
    manipulation = [r for r in rows if "success_rate" in r and "@" not in r["method"]]
    robot_data = {r["dataset"] for r in manipulation}
    robot_prefs = [r for r in rows if r["dataset"] in robot_data and r["method"] == "prefs"]
    robot_contexts = [r for r in rows if r["dataset"] in robot_data and "@" in r["method"]]
    rows = [r for r in rows if r["dataset"] not in robot_data]
    for r in rows:
        groups[(r["steps"], r["preset"])].append(r)
    machines = sorted({r["machine"] for r in rows})
    lines = ["# Benchmark results", "",
             f"Generated by `{command}` from `{source}` (edit the harness, not this file). "
             "Normalised scores (0 = D4RL's random, 100 = "
             "its expert return), mean +- std over seeds, each seed's final policy evaluated "
             "on 10 episodes.", "",
             "Machine: " + "; ".join(machines) if machines else "No results yet.", ""]
    lines.extend(summary_section(rows))
    notes = path.with_name(f"{path.stem}_NOTES.md")  # RESULTS.md reads RESULTS_NOTES.md
    if notes.exists():
        lines.extend(["What the tables show and what they point to: [Reading these "
                      "numbers](#reading-these-numbers), at the end.", ""])
    for (steps, preset), group in sorted(groups.items()):
        lines.extend(budget_section(group, steps, preset, source))
    if manipulation:
        lines.extend(manipulation_section(manipulation, robot_prefs, robot_contexts))
    if notes.exists():
        lines.extend(["## Reading these numbers", "", notes.read_text().strip(), ""])
    from oppo_sb.save_util import atomic_bytes

    atomic_bytes(path, "\n".join(lines).encode())


AIM_DATASETS = ("hopper-medium-replay", "hopper-medium", "walker2d-medium-replay",
                "walker2d-medium", "halfcheetah-medium-replay", "halfcheetah-medium")
AIM_STEPS = 30000
PLANNED_STEPS = {"walker2d-medium": 10000, "halfcheetah-medium-replay": 10000,
                 "halfcheetah-medium": 10000}
"""The benchmark plan's shorter budgets (every other dataset: AIM_STEPS)."""
AIM_READS_Z = 0.2  # own-z action error at least this much below the shuffled one


def aim_rows(source: str, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One results file's standing against the aim, dataset by dataset, at the longest
    budget where OPPO (with its table-f figures) and IQL+r_psi were both measured with the
    default config and labels."""
    plain = [r for r in with_later_measurements(rows) if shown_variant(r) == ""
             and r["labels"] == DEFAULT_LABELS and "success_rate" not in r]
    return [a for d in sorted({r["dataset"] for r in plain})
            if (a := _standing(source, d, select(plain, dataset=d)))]


def other_label_aim_rows(source: str, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`aim_rows` on each other label set that OPPO ran (table a'): OPPO in its row's
    config, IQL+r_psi and OPPO's z_low on the same labels."""
    shown = [{**r, "variant": shown_variant(r)} for r in with_later_measurements(rows)
             if "success_rate" not in r]
    out = []
    for d, n, h, v in other_label_sets(shown):
        if a := _standing(source, d, on_label_set(shown, d, n, h, v)):
            out.append({**a, "labels": label_set_name(n, h, v)})
    return out


def _standing(source: str, d: str, here: list[dict[str, Any]]) -> dict[str, Any] | None:
    """One dataset's aim figures from ``here`` (its rows of one config and label set) at the
    longest budget with both OPPO (with table f's figures) and IQL+r_psi, or None."""
    oppo = [r for r in select(here, method="oppo") if "context_use" in r]
    budgets = sorted({(r["steps"], r["preset"]) for r in oppo}
                     & {(r["steps"], r["preset"]) for r in select(here, method="iql+rpsi")})
    if not budgets:
        return None
    steps, preset = budgets[-1]
    here = select(here, steps=steps, preset=preset)
    mine = [r for r in oppo if (r["steps"], r["preset"]) == (steps, preset)]
    own = float(np.mean([r["context_use"]["own"] for r in mine]))
    shuffled = float(np.mean([r["context_use"]["shuffled"] for r in mine]))
    low = select(here, method="oppo@z_low")
    return {"source": source, "dataset": d, "steps": steps, "preset": preset,
            "lower": 1 - own / shuffled, "own": own, "shuffled": shuffled,
            "episode": context_mean(mine, "episode"),
            "z_low": verdict(mine, low) if low else "-",
            "rpsi": verdict(mine, select(here, method="iql+rpsi")),
            "cells": f"{cell(mine)} against {cell(select(here, method='iql+rpsi'))}"}


ERRORS_HEADER = "own / same-episode / shuffled z error"


def _errors(a: dict[str, Any]) -> str:
    """One aim row's table-f errors: own, same episode (:func:`context_mean`), shuffled, and
    how much lower own is than shuffled."""
    return f"{a['own']:.4f} / {a['episode']} / {a['shuffled']:.4f} ({a['lower']:.0%} lower)"


def aim_section(results: dict[str, list[dict[str, Any]]]) -> list[str]:
    """The aim (at >= AIM_STEPS steps: the policy reads z, z* > z_low on every dataset, OPPO
    >= IQL+r_psi on at least 4 of the 6 MuJoCo datasets) against every results file's rows."""
    def order(a: dict[str, Any]) -> tuple[Any, ...]:
        return (AIM_DATASETS.index(a["dataset"]) if a["dataset"] in AIM_DATASETS
                else len(AIM_DATASETS), a["dataset"], a["source"], a.get("labels", ""))

    found = sorted((a for source, rows in results.items() for a in aim_rows(source, rows)),
                   key=order)
    body = [[a["dataset"], f"`{a['source']}`", f"{a['steps']}, {a['preset']}",
             _errors(a), a["z_low"], a["rpsi"], a["cells"]] for a in found]
    lines = ["## The aim, across the results files", "",
             f"The aim: at >= {AIM_STEPS} gradient steps OPPO's policy reads z (its action "
             f"error with its own z at least {AIM_READS_Z:.0%} below a shuffled z, table f), "
             "z* scores above z_low on every dataset, and OPPO >= IQL+r_psi (the two-step "
             f"pipeline on the same labels) on at least 4 of the {len(AIM_DATASETS)} MuJoCo "
             "datasets. Each row is one results file (one machine's build of the data) at "
             "the longest budget where OPPO and IQL+r_psi were both measured (default config, "
             f"{DEFAULT_LABELS} labels); verdicts as in each file's summary. The middle "
             "error is under another window's z from the same episode (table f; - where no "
             "run measured it): near the own-z error, z says what the episode is like, which "
             "a context chosen once for an episode can supply; near the shuffled one, it "
             "says what the window's own actions were.", ""]
    if not body:
        return [*lines, "Nothing measured yet.", ""]
    lines += markdown(["dataset", "results", "budget", ERRORS_HEADER,
                       "z* > z_low", "OPPO >= IQL+r_psi", "cells"], body)

    def count(at_least: int | None) -> tuple[list[str], list[str]]:
        rows = [a for a in found if a["dataset"] in AIM_DATASETS and a["steps"] >= (
            PLANNED_STEPS.get(a["dataset"], AIM_STEPS) if at_least is None else at_least)]
        measured = sorted({a["dataset"] for a in rows}, key=AIM_DATASETS.index)
        longest = {d: max(a["steps"] for a in rows if a["dataset"] == d) for d in measured}
        held = [d for d in measured if all(a["rpsi"] == "holds" for a in rows
                                          if a["dataset"] == d and a["steps"] == longest[d])]
        return measured, held

    planned = ", ".join(f"{d} {n}" for d, n in PLANNED_STEPS.items())
    for at_least in (AIM_STEPS, None, 1):
        measured, held = count(at_least)
        where = {AIM_STEPS: f"at >= {AIM_STEPS} steps", 1: "at any budget"}.get(
            at_least or 0, f"at the benchmark plan's budgets ({AIM_STEPS} steps; {planned})")
        missing = [d for d in AIM_DATASETS if d not in measured]
        lines += ["", f"{where.capitalize()}: OPPO >= IQL+r_psi holds on {len(held)} of "
                  f"{len(AIM_DATASETS)} datasets ({', '.join(held) or 'none'}; a dataset "
                  "counts where every row at its longest budget holds)"
                  + (f"; not measured: {', '.join(missing)}." if missing else ".")]
    reads = [a for a in found if a["steps"] >= AIM_STEPS]
    lines += ["", f"At >= {AIM_STEPS} steps the policy reads z on "
              f"{sum(a['lower'] >= AIM_READS_Z for a in reads)} of {len(reads)} rows and z* > "
              f"z_low holds on {sum(a['z_low'] == 'holds' for a in reads)} of {len(reads)}. "
              f"The aim is {'met' if _aim_met(reads) else 'not met'}.", ""]
    other = sorted((a for source, rows in results.items()
                    for a in other_label_aim_rows(source, rows)), key=order)
    if other:
        lines += ["## The same figures on other label sets", "",
                  "Each OPPO config and label set of table (a') (the public code's teacher "
                  "scores the 200 steps from a segment's start), against IQL+r_psi on the same "
                  "labels; not counted above, which reads the default config and labels.", "",
                  *markdown(["dataset", "results", "labels", "budget", ERRORS_HEADER,
                             "z* > z_low", "OPPO >= IQL+r_psi", "cells"],
                            [[a["dataset"], f"`{a['source']}`", a["labels"],
                              f"{a['steps']}, {a['preset']}", _errors(a),
                              a["z_low"], a["rpsi"], a["cells"]] for a in other]), ""]
    return lines


def _aim_met(rows: list[dict[str, Any]]) -> bool:
    held = {a["dataset"] for a in rows if a["rpsi"] == "holds"} - {
        a["dataset"] for a in rows if a["rpsi"] != "holds"}
    return (len(held & set(AIM_DATASETS)) >= 4 and bool(rows)
            and all(a["lower"] >= AIM_READS_Z and a["z_low"] == "holds" for a in rows)
            and {a["dataset"] for a in rows} >= set(AIM_DATASETS))


def write_aim(results: dict[str, list[dict[str, Any]]], path: Path, command: str) -> None:
    from oppo_sb.save_util import atomic_bytes

    sources = ", ".join(f"`{s}`" for s in results)
    text = ["# Where the aim stands", "",
            f"Generated by `{command}` from {sources} (edit the harness, not this file).", "",
            *aim_section(results)]
    atomic_bytes(path, "\n".join(text).encode())
