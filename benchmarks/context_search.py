"""Can any dataset context make the policy act well? One saved OPPO model deployed, in turn,
with the embedding of every K-step window (one each ``--every`` steps) of the dataset's best
episodes by return, each scored on env seeds no benchmark row uses (the choice) and on the
harness's seeds 1000-1009 (the report), beside z*.

Choosing a context by its return in the env is an oracle an offline method does not have:
the chosen window's score is the policy's ceiling over these contexts, not a deployable
score. It tells a policy that cannot act well under any context from one whose context was
placed badly. The rank correlation between a window's own K-step return (what the scripted
teacher ranks by) and its score says whether that return points at the good contexts.

    python benchmarks/context_search.py --dataset hopper-medium-replay \\
        --model "benchmarks/runs/hopper-medium-replay/oppo[alpha=0.1]-l1000-s0-30000-cpu.zip"
"""

from __future__ import annotations

import numpy as np
from harness import EVAL_SEED, context_returns, load_saved_model, saved_model_parser

from oppo_sb.minari_io import normalized_score


def _ranks(values: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(values)).astype(float)


def main() -> None:
    parser = saved_model_parser(__doc__.split("\n\n")[0], 2000,
                                "first env seed of the choice (the report uses 1000-1009)")
    parser.add_argument("--episodes", type=int, default=5,
                        help="the best episodes by return whose windows are tried")
    parser.add_argument("--every", type=int, default=40, help="steps between window starts")
    args = parser.parse_args()
    data, model = load_saved_model(args, "context_search")
    if data.rewards is None:
        raise SystemExit("context_search: the dataset has no rewards to rank episodes by")
    returns = data.episode_returns()
    K = model.config.context_len
    positions, starts = [], []
    for position in np.argsort(-returns)[:args.episodes]:
        for start in range(0, int(data.lengths[position]) - K + 1, args.every):
            positions.append(int(position))
            starts.append(start)
    if not positions:
        raise SystemExit(f"context_search: no episode among the best {args.episodes} has "
                         f"{K} steps")
    index = np.array(positions), np.array(starts), np.full(len(positions), K)
    windows = data.gather(*index)
    window_returns = data.segment_returns(*index)
    contexts = {"z*": model.context,
                **{f"{p}:{s}": z for p, s, z in zip(positions, starts, model.encode(windows),
                                                    strict=True)}}

    def scores(seed: int) -> dict[str, float]:
        out = {}  # normalised where the dataset names reference scores, else raw returns
        for name, r in context_returns(model, data.env_spec.id, contexts, 10, seed).items():
            mean = float(np.mean(r))
            normalized = normalized_score(mean, data.ref_scores)
            out[name] = mean if normalized is None else normalized
        return out

    choice, report = scores(args.seed), scores(EVAL_SEED)
    names = list(contexts)[1:]
    chosen = max(names, key=choice.__getitem__)
    reported = np.array([report[n] for n in names])
    print(f"{args.dataset}, {args.model}: {len(names)} windows of {K} steps from the best "
          f"{args.episodes} episodes (returns {returns.max():.1f} to "
          f"{np.sort(returns)[-args.episodes]:.1f}), every {args.every} steps")
    print(f"{'context':<12} {'K-step return':>13} {'choice':>7} {'report':>7}")
    print(f"{'z*':<12} {'':>13} {choice['z*']:7.1f} {report['z*']:7.1f}")
    for name, window_return in sorted(zip(names, window_returns, strict=True),
                                      key=lambda item: -choice[item[0]]):
        print(f"{name:<12} {window_return:13.1f} {choice[name]:7.1f} {report[name]:7.1f}")
    rank_corr = float(np.corrcoef(_ranks(window_returns), _ranks(reported))[0, 1])
    print(f"chosen on seeds {args.seed}+: {chosen}, reported {report[chosen]:.1f} against "
          f"z*'s {report['z*']:.1f}; windows' median {np.median(reported):.1f}; rank "
          f"correlation of a window's own return with its report {rank_corr:+.2f}")


if __name__ == "__main__":
    main()
