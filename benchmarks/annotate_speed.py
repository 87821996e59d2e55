"""How fast the labelling page is: renderer frames per second, and seconds from an answer
(a click in a real browser) to the next pair on screen.

    python benchmarks/annotate_speed.py                        # Hopper-v5, 20-step segments
    python benchmarks/annotate_speed.py --dataset minari:hopper-medium-replay --answers 20

Needs Debian's chromium, Playwright (the dev extra) and headless OpenGL (MUJOCO_GL=egl by
default). Without --dataset it records a few Hopper-v5 episodes of random actions itself.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

from oppo_sb import TrajectoryDataset
from oppo_sb.annotate.server import AnnotationServer
from oppo_sb.annotate.store import AnswerStore


def random_hopper(episodes: int = 8, steps: int = 200) -> TrajectoryDataset:
    env = gym.make("Hopper-v5")
    rng = np.random.default_rng(0)
    obs, acts = [], []
    for k in range(episodes):
        o, _ = env.reset(seed=k)
        ep_obs, ep_act = [], []
        for _ in range(steps):
            a = rng.uniform(-0.3, 0.3, 3).astype(np.float32)
            ep_obs.append(o)
            ep_act.append(a)
            o, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        obs.append(np.array(ep_obs))
        acts.append(np.array(ep_act))
    env.close()
    return TrajectoryDataset(obs, acts, dataset_id="bench/hopper/random-v0",
                             env_spec=gym.spec("Hopper-v5"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", help="a Minari id (default: random Hopper-v5 episodes)")
    parser.add_argument("--segment-len", type=int, default=20)
    parser.add_argument("--answers", type=int, default=12)
    parser.add_argument("--think", type=float, default=2.0,
                        help="seconds each pair is watched before answering")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    from oppo_sb.minari_io import as_trajectory_dataset

    data = as_trajectory_dataset(args.dataset) if args.dataset else random_hopper()
    with tempfile.TemporaryDirectory() as tmp:
        store = AnswerStore(data, Path(tmp) / "prefs", args.answers + 1, args.segment_len, 0,
                            "bench")
        server = AnnotationServer(store, port=0)
        if server.session.media.mode != "video":
            raise SystemExit(f"cannot render here: {server.session.media.reason}")
        threading.Thread(target=server.httpd.serve_forever, daemon=True).start()
        chromium = shutil.which("chromium") or shutil.which("chromium-browser")
        latencies = []
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
            page = browser.new_page()
            started = time.perf_counter()
            page.goto(server.url)
            page.wait_for_selector("body[data-query='0']", state="attached", timeout=120_000)
            first = time.perf_counter() - started
            for k in range(args.answers):
                time.sleep(args.think)
                begun = time.perf_counter()
                page.click("button[data-choice='left']")
                page.wait_for_selector(f"body[data-query='{k + 1}']", state="attached",
                                       timeout=120_000)
                latencies.append(time.perf_counter() - begun)
            browser.close()
        server.httpd.shutdown()
        server.close()
        per_frame = server.session.media.seconds_per_frame
    print(f"renderer: {1 / statistics.median(per_frame):.1f} frames/s (median over "
          f"{len(per_frame)} pairs of {args.segment_len}-step segments, 240x180)")
    print(f"page open to first pair on screen: {first:.2f} s")
    print(f"answer to next pair on screen: median {statistics.median(latencies):.3f} s, max "
          f"{max(latencies):.3f} s over {len(latencies)} answers ({args.think:.1f} s watching "
          "each pair, so the next one renders meanwhile)")


if __name__ == "__main__":
    main()
