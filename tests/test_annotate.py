"""oppo-sb annotate: the answer store, the renderer, the server's rules, a kill, a browser."""

from __future__ import annotations

import http.client
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from oppo_sb import OPPO, PreferenceSet, TrajectoryDataset, scripted_preferences
from oppo_sb.annotate.render import SegmentRenderer, why_not_renderable
from oppo_sb.annotate.server import AnnotationServer
from oppo_sb.annotate.store import AnswerStore, agreement_report
from oppo_sb.errors import OPPOError
from tests.conftest import TINY

L = 6  # segment length of these tests


def recorded(env_id: str, episodes: int = 6) -> TrajectoryDataset:
    """Short episodes of random actions, recorded with their env spec."""
    env = gym.make(env_id)
    rng = np.random.default_rng(0)
    obs, acts, rews = [], [], []
    for episode in range(episodes):
        o, _ = env.reset(seed=episode)
        ep_obs, ep_act, ep_rew = [], [], []
        for _ in range(25):
            a = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            ep_obs.append(o)
            ep_act.append(a)
            o, r, term, trunc, _ = env.step(a)
            ep_rew.append(r)
            if term or trunc:
                break
        obs.append(np.array(ep_obs))
        acts.append(np.array(ep_act))
        rews.append(np.array(ep_rew))
    env.close()
    return TrajectoryDataset(obs, acts, rews, episode_ids=np.arange(episodes) * 10 + 3,
                             dataset_id="test/hopper/random-v0", env_spec=gym.spec(env_id))


@pytest.fixture(scope="module")
def hopper() -> TrajectoryDataset:
    return recorded("Hopper-v5")


def store(data: TrajectoryDataset, folder: Path, who: str = "alice", n: int = 8,
          seed: int = 0) -> AnswerStore:
    return AnswerStore(data, folder, n, L, seed, who)


def rows(folder: Path) -> list[tuple[str, int, float]]:
    prefs = PreferenceSet.load(folder)
    if len(prefs) == 0:
        return []
    return [(str(a), int(q), float(y)) for a, q, y in
            zip(prefs["annotator_id"], prefs["query_id"], prefs["y"], strict=True)]


# ------------------------------------------------------------------------------- the store
def test_store_writes_each_answer_and_resumes(hopper, tmp_path):
    folder = tmp_path / "prefs"
    s = store(hopper, folder)
    meta = json.loads((folder / "metadata.json").read_text())
    assert meta["source"] == "human" and meta["dataset_id"] == "test/hopper/random-v0"
    assert meta["teacher"]["sampler"] == {"num_queries": 8, "segment_len": L, "seed": 0}
    assert s.next_query().query_id == 0
    assert s.answer(0, "left") and s.answer(1, "right") and s.answer(2, "skip")
    assert s.answer(3, "equal")
    assert not s.answer(3, "left")  # the first answer stands
    assert rows(folder) == [("alice", 0, 0.0), ("alice", 1, 1.0), ("alice", 3, 0.5)]
    assert s.undo() == 3 and s.undo() == 2  # back through the skip too
    assert rows(folder) == [("alice", 0, 0.0), ("alice", 1, 1.0)]
    assert s.next_query().query_id == 2
    s.answer(2, "skip")

    again = store(hopper, folder)  # a restart: same pairs, goes on after the last one
    assert again.next_query().query_id == 3
    assert again.queries == s.queries
    assert again.undo() is None  # undo covers this session's answers only

    bob = store(hopper, folder, who="bob")  # a second annotator: own rows, same pairs
    assert bob.next_query().query_id == 0
    bob.answer(0, "right")
    assert rows(folder)[-1] == ("bob", 0, 1.0) and len(rows(folder)) == 3

    prefs = PreferenceSet.load(folder)  # what train reads, pointing into the dataset
    prefs.validate(hopper)
    q = s.queries[1]
    assert (prefs["episode_id_i"][1], prefs["start_i"][1]) == (hopper.episode_ids[q.position_i],
                                                               q.start_i)
    assert not list(folder.glob(".*.tmp"))


def test_queries_are_the_scripted_teachers_pairs(hopper, tmp_path):
    s = store(hopper, tmp_path / "p", n=20, seed=3)
    scripted = scripted_preferences(hopper, 20, L, seed=3)
    position = {int(e): k for k, e in enumerate(hopper.episode_ids)}
    assert [(q.position_i, q.start_i, q.position_j, q.start_j) for q in s.queries] == [
        (position[int(a)], int(b), position[int(c)], int(d)) for a, b, c, d in zip(
            scripted["episode_id_i"], scripted["start_i"], scripted["episode_id_j"],
            scripted["start_j"], strict=True)]


def test_store_refuses_a_set_it_cannot_continue(hopper, dataset, tmp_path):
    folder = tmp_path / "prefs"
    store(hopper, folder)
    with pytest.raises(OPPOError, match="sampled with --queries 8 --segment-len 6 --seed 0"):
        store(hopper, folder, n=9)
    with pytest.raises(OPPOError, match="holds labels for dataset test/hopper/random-v0"):
        AnswerStore(dataset, folder, 8, 5, 0, "alice")
    scripted_preferences(hopper, 5, L).save(tmp_path / "scripted")
    with pytest.raises(OPPOError, match="scripted set, not one made by 'oppo-sb annotate'"):
        store(hopper, tmp_path / "scripted")
    (tmp_path / "other").mkdir()
    with pytest.raises(OPPOError, match="not a preference set"):
        store(hopper, tmp_path / "other")
    with pytest.raises(OPPOError, match="annotate writes a folder"):
        store(hopper, tmp_path / "p.zip")
    with pytest.raises(OPPOError, match="--annotator"):
        store(hopper, tmp_path / "x", who="a,b")


def test_train_reads_an_annotated_set(dataset, tmp_path, env):
    s = AnswerStore(dataset, tmp_path / "prefs", 12, 5, 0, "alice")
    for q in s.queries:
        s.answer(q.query_id, ["left", "right", "equal"][q.query_id % 3])
    model = OPPO(env, config=TINY, seed=0, device="cpu")
    model.learn(dataset, tmp_path / "prefs", total_steps=3, log_interval=0)
    assert model.num_timesteps == 3


def test_report_agreement(hopper, tmp_path):
    folder = tmp_path / "prefs"
    truth = scripted_preferences(hopper, 8, L, seed=0)["y"]
    alice, bob = store(hopper, folder), store(hopper, folder, who="bob")
    names = {0.0: "left", 1.0: "right", 0.5: "equal"}
    for q in range(8):
        alice.answer(q, names[float(truth[q])])  # the teacher's own answers
        bob.answer(q, names[1.0 - float(truth[q])] if q < 2 else names[float(truth[q])])
    lines = agreement_report(PreferenceSet.load(folder), hopper)
    assert lines[0].startswith("alice: 8 answers") and "scripted teacher 100% of 8" in lines[0]
    assert "scripted teacher 75% of 8" in lines[1]
    assert lines[2].startswith("alice with bob: 75% of 8")


# ---------------------------------------------------------------------------- the renderer
def renderer_or_skip(data: TrajectoryDataset) -> SegmentRenderer:
    try:
        return SegmentRenderer(data)
    except RuntimeError as exc:
        pytest.skip(f"no headless OpenGL here: {exc}")


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5"])
def test_frames_restore_the_recorded_pose(env_id, hopper):
    data = hopper if env_id == "Hopper-v5" else recorded(env_id, episodes=2)
    r = renderer_or_skip(data)
    try:
        frames = r.frames(1, 2, L)
        assert frames.shape == (L, 180, 240, 3) and frames.dtype == np.uint8
        assert frames.std() > 10 and np.abs(np.diff(frames.astype(int), axis=0)).mean() > 0.1
        # the pose of the last frame gives back the recorded observation
        last = data.observations[data.offsets[1] + 2 + L - 1]
        r.env.data.qpos[:] = r.data.qpos
        r.env.data.qvel[:] = r.data.qvel
        np.testing.assert_allclose(r.env._get_obs(), last, rtol=1e-5, atol=1e-5)
        # root x integrated from the recorded forward velocity (qvel[0], after qpos[1:])
        first = data.offsets[1] + 2
        velocity = data.observations[first:first + L, r.model.nq - 1]
        assert r.data.qpos[0] == pytest.approx(velocity.sum() * r.env.dt, rel=1e-5)
    finally:
        r.close()


def test_unrenderable_datasets_say_why(dataset, hopper):
    assert why_not_renderable(hopper) is None
    assert "not a MuJoCo environment" in why_not_renderable(dataset)
    bare = TrajectoryDataset([hopper.observations[:10]], [hopper.actions[:10]])
    assert why_not_renderable(bare) == "the dataset records no environment"


# ------------------------------------------------------------------- the server's own rules
@pytest.fixture()
def server(hopper, tmp_path):
    srv = AnnotationServer(store(hopper, tmp_path / "prefs"), port=0)
    thread = threading.Thread(target=srv.httpd.serve_forever, daemon=True)
    thread.start()
    yield srv
    srv.httpd.shutdown()
    srv.close()


def request(port: int, method: str, path: str, body: object = None,
            headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=60)
    data = None if body is None else json.dumps(body).encode()
    conn.request(method, path, data, {"Host": f"127.0.0.1:{port}", **(headers or {})})
    response = conn.getresponse()
    return response.status, response.read()


def token_of(port: int) -> str:
    status, page = request(port, "GET", "/")
    assert status == 200
    return re.search(rb'name="token" content="([^"]+)"', page).group(1).decode()


def test_server_refuses_other_origins_and_unknown_queries(server, tmp_path):
    port, token = server.port, token_of(server.port)
    ok = {"X-Annotate-Token": token}
    assert request(port, "GET", "/api/state")[0] == 200
    assert request(port, "GET", "/api/state", headers={"Host": "evil.example:80"})[0] == 403
    assert request(port, "GET", "/api/state",
                   headers={"Origin": "http://evil.example"})[0] == 403
    answer = {"query_id": 0, "choice": "left"}
    assert request(port, "POST", "/api/answer", answer)[0] == 403  # no token
    assert request(port, "POST", "/api/answer", answer,
                   {**ok, "Origin": "http://evil.example"})[0] == 403
    assert request(port, "POST", "/api/answer", {"query_id": 7, "choice": "left"}, ok)[0] == 409
    assert request(port, "POST", "/api/answer", {"query_id": 1, "choice": "left"}, ok)[0] == 409
    assert request(port, "POST", "/api/answer", {"query_id": 0, "choice": "best"}, ok)[0] == 400
    for path in ("/../metadata.json", "/media/0/../../metadata.json", "/pairs.csv",
                 "/media/7/left", "/media/0/up", "//etc/passwd"):
        assert request(port, "GET", path)[0] == 404, path
    assert rows(tmp_path / "prefs") == []
    status, body = request(port, "POST", "/api/answer", answer, ok)
    assert status == 200 and json.loads(body)["query"]["id"] == 1
    assert rows(tmp_path / "prefs") == [("alice", 0, 0.0)]
    status, png = request(port, "GET", "/media/1/right")
    if server.session.media.mode == "video":
        assert status == 200 and png.startswith(b"\x89PNG")


def test_curves_where_the_dataset_cannot_be_rendered(dataset, tmp_path):
    srv = AnnotationServer(AnswerStore(dataset, tmp_path / "p", 4, 5, 0, "alice"), port=0)
    thread = threading.Thread(target=srv.httpd.serve_forever, daemon=True)
    thread.start()
    try:
        state = json.loads(request(srv.port, "GET", "/api/state")[1])
        assert state["mode"] == "curves" and "not a MuJoCo environment" in state["reason"]
        curves = json.loads(request(srv.port, "GET", "/media/0/left")[1])
        assert len(curves["states"]) == dataset.obs_dim and len(curves["states"][0]) == 5
        assert len(curves["actions"]) == dataset.act_dim
    finally:
        srv.httpd.shutdown()
        srv.close()


# ------------------------------------------------------------------------ the command, killed
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_cli(args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "oppo_sb.cli.main", "annotate", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def wait_for_url(proc: subprocess.Popen[str]) -> int:
    assert proc.stdout is not None
    for line in proc.stdout:
        match = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        if match:
            return int(match.group(1))
    raise AssertionError(f"the server printed no URL (exit {proc.wait()})")


@pytest.fixture()
def hopper_in_store(hopper, minari_store):
    from oppo_sb.minari_io import write_minari

    episodes = range(hopper.num_episodes)
    obs = [np.vstack([hopper.observations[hopper.offsets[k]:hopper.offsets[k + 1]],
                      hopper.observations[hopper.offsets[k + 1] - 1:hopper.offsets[k + 1]]])
           for k in episodes]
    write_minari("test/hopper/random-v0", obs,
                 [hopper.actions[hopper.offsets[k]:hopper.offsets[k + 1]] for k in episodes],
                 [hopper.rewards[hopper.offsets[k]:hopper.offsets[k + 1]] for k in episodes],
                 "Hopper-v5")
    return {**os.environ, "MINARI_DATASETS_PATH": str(minari_store)}


def test_a_killed_server_loses_no_answer_and_resumes(hopper_in_store, tmp_path):
    out = tmp_path / "prefs"
    args = ["minari:test/hopper/random-v0", "-o", str(out), "--queries", "6",
            "--segment-len", str(L), "--annotator", "alice", "--port", str(free_port())]
    proc = start_cli(args, hopper_in_store)
    try:
        port = wait_for_url(proc)
        token = {"X-Annotate-Token": token_of(port)}
        for q, choice in enumerate(["left", "right", "equal"]):
            assert request(port, "GET", "/api/state")[0] == 200
            assert request(port, "POST", "/api/answer", {"query_id": q, "choice": choice},
                           token)[0] == 200
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert rows(out) == [("alice", 0, 0.0), ("alice", 1, 1.0), ("alice", 2, 0.5)]

    proc = start_cli(args, hopper_in_store)
    try:
        port = wait_for_url(proc)
        state = json.loads(request(port, "GET", "/api/state")[1])
        assert state["done"] == 3 and state["query"]["id"] == 3
        busy = start_cli([*args[:-1], str(port)], hopper_in_store)  # the port is taken now
        text = busy.communicate(timeout=120)[0]
        assert busy.returncode == 2 and text.strip().splitlines() == [
            f"error: port {port} is in use; pass --port with a free one (0 picks any)"]
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)  # a loaded machine shuts down slowly
    assert rows(out) == [("alice", 0, 0.0), ("alice", 1, 1.0), ("alice", 2, 0.5)]


def test_cli_refusals_are_one_line(hopper_in_store, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from oppo_sb.cli.main import app

    monkeypatch.setenv("MINARI_DATASETS_PATH", hopper_in_store["MINARI_DATASETS_PATH"])
    runner = CliRunner()
    dataset = "minari:test/hopper/random-v0"
    scripted = tmp_path / "scripted"
    assert runner.invoke(app, ["label", dataset, "-o", str(scripted), "--queries", "3",
                               "--segment-len", str(L)]).exit_code == 0
    cases = [
        (["minari:test/hopper/none-v0", "-o", str(tmp_path / "a")], "test/hopper/none-v0"),
        ([dataset, "-o", str(scripted)], "not one made by"),
        ([dataset, "-o", str(tmp_path / "a"), "--queries", "0"], "--queries must be >= 1"),
        ([dataset, "-o", str(tmp_path / "a"), "--segment-len", "500"], "longest episode"),
        ([dataset], "annotate needs a dataset and -o"),
    ]
    with socket.socket() as taken:  # a port in use, for a set that does not exist yet
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases.append(([dataset, "-o", str(tmp_path / "a"), "--segment-len", str(L), "--port",
                       str(port)], f"port {port} is in use"))
        for args, expected in cases:
            out = runner.invoke(app, ["annotate", *args])
            lines = out.stderr.strip().splitlines()
            assert out.exit_code == 2 and len(lines) == 1 and expected in lines[0], out.stderr
    assert not (tmp_path / "a").exists()
    out = runner.invoke(app, ["annotate", "--report", str(scripted)])
    assert out.exit_code == 0 and "no annotated pairs in this set (source: scripted)" in out.stdout


# ----------------------------------------------------------------------------- the browser
def chromium() -> str:
    pytest.importorskip("playwright.sync_api", reason="Playwright is not installed")
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no Chromium on this machine (Debian: apt-get install chromium)")


def test_in_a_real_browser(hopper, tmp_path):
    executable = chromium()
    from playwright.sync_api import sync_playwright

    folder = tmp_path / "prefs"
    srv = AnnotationServer(store(hopper, folder), port=0, fps=20)
    if srv.session.media.mode != "video":
        srv.close()
        pytest.skip(f"no headless OpenGL here: {srv.session.media.reason}")
    thread = threading.Thread(target=srv.httpd.serve_forever, daemon=True)
    thread.start()
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=executable,
                                        args=["--no-sandbox", "--disable-gpu"])
            page = browser.new_page()
            page.goto(srv.url)

            def on_screen(query: int) -> None:
                page.wait_for_selector(f"body[data-query='{query}']", state="attached",
                                       timeout=60_000)

            on_screen(0)
            draws = [page.eval_on_selector(f"#{side}", "c => Number(c.dataset.draws)")
                     for side in ("left", "right")]
            time.sleep(0.6)
            for side, before in zip(("left", "right"), draws, strict=True):
                after = page.eval_on_selector(f"#{side}", "c => Number(c.dataset.draws)")
                assert after >= before + 3, f"the {side} segment does not play"
                pixels = page.eval_on_selector(f"#{side}", """c => {
                    const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                    let lo = 255, hi = 0;
                    for (let k = 0; k < d.length; k += 4) {
                        lo = Math.min(lo, d[k]); hi = Math.max(hi, d[k]); }
                    return hi - lo; }""")
                assert pixels > 50, f"the {side} canvas is blank"
            left, right = (page.locator(f"#{side}").bounding_box() for side in ("left", "right"))
            assert left["x"] + left["width"] <= right["x"] and left["y"] == right["y"]  # styled
            assert page.inner_text("#progress") == "1 of 8"
            assert page.inner_text("#annotator") == "alice"
            page.keyboard.press("ArrowLeft")
            on_screen(1)
            page.click("button[data-choice='right']")
            on_screen(2)
            page.keyboard.press("s")
            on_screen(3)
            page.keyboard.press("ArrowUp")
            on_screen(4)
            page.keyboard.press("u")  # takes back the equal answer on pair 3
            on_screen(3)
            page.reload()
            on_screen(3)
            page.click("button[data-choice='equal']")
            on_screen(4)
            assert page.inner_text("#progress") == "5 of 8"
            browser.close()
    finally:
        srv.httpd.shutdown()
        srv.close()
    assert rows(folder) == [("alice", 0, 0.0), ("alice", 1, 1.0), ("alice", 3, 0.5)]
