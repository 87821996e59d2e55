"""How much of a results cell is evaluation noise? One saved OPPO model scored under z*, z*
rescaled and the nearest dataset embedding (table g's contexts) on more episodes, from env
seeds no benchmark row uses, beside the 10-episode figure the harness recorded.

    python benchmarks/eval_noise.py --dataset hopper-medium-replay \\
        --model "benchmarks/runs/hopper-medium-replay/oppo[alpha=0.05]-l50000-s0-h200-30000-cpu.zip"
"""

from __future__ import annotations

import numpy as np
from harness import context_returns, load_saved_model, saved_model_parser

from oppo_sb.analysis import deployment_contexts
from oppo_sb.minari_io import normalized_score


def main() -> None:
    parser = saved_model_parser(__doc__.split("\n\n")[0], 2000,
                                "first env seed (the harness evaluates on 1000-1009)")
    parser.add_argument("--episodes", type=int, default=50)
    args = parser.parse_args()
    data, model = load_saved_model(args, "eval_noise")
    contexts = {"z*": model.context, **deployment_contexts(model, data)}
    print(f"{args.dataset}, {args.model}: {args.episodes} episodes from env seed {args.seed}")
    refs = data.ref_scores  # raw returns where the dataset names no reference scores
    for name, returns in context_returns(model, data.env_spec.id, contexts, args.episodes,
                                         args.seed).items():
        scores = returns if refs is None else np.array(
            [normalized_score(float(r), refs) for r in returns], dtype=float)
        print(f"{name:<12} {scores.mean():6.1f}  episode std {scores.std():5.1f}  "
              f"standard error {scores.std(ddof=1) / np.sqrt(len(scores)):4.1f}", flush=True)


if __name__ == "__main__":
    main()
