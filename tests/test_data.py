import contextlib

import numpy as np
import pytest

from oppo_sb import OPPOError, TrajectoryDataset
from oppo_sb.envs.toy import behaviour_episodes
from oppo_sb.minari_io import as_trajectory_dataset, load_minari, write_minari


def _episodes(lengths, obs_dim=3):
    rng = np.random.default_rng(0)
    obs = [rng.normal(size=(n, obs_dim)).astype(np.float32) for n in lengths]
    act = [rng.uniform(-1, 1, size=(n, 2)).astype(np.float32) for n in lengths]
    return obs, act


def test_windows_are_left_padded_and_aligned():
    obs, act = _episodes([3, 10])
    ds = TrajectoryDataset(obs, act)
    batch = ds.sample_windows(np.random.default_rng(0), 256, 5)
    assert batch.states.shape == (256, 5, 3) and batch.mask.shape == (256, 5)
    for k in range(256):
        n = int(batch.mask[k].sum())
        assert batch.mask[k, 5 - n:].all() and not batch.mask[k, :5 - n].any()
        end = int(batch.timesteps[k, -1])
        episode = next(e for e in range(2) if np.allclose(
            obs[e][end] if end < len(obs[e]) else np.nan, batch.states[k, -1]))
        assert np.allclose(batch.actions[k, -1], act[episode][end])
        assert (batch.states[k, ~batch.mask[k]] == 0).all()


def test_windows_sample_episodes_in_proportion_to_length():
    obs, act = _episodes([10, 90])
    ds = TrajectoryDataset(obs, act)
    batch = ds.sample_windows(np.random.default_rng(1), 20_000, 4)
    from_short = np.isin(batch.states[:, -1, 0], obs[0][:, 0]).mean()
    assert abs(from_short - 0.1) < 0.02


def test_partner_windows_come_from_the_same_episode_and_share_no_step_where_it_can():
    obs, act = _episodes([1, 6, 60])
    ds, K = TrajectoryDataset(obs, act), 10
    rng = np.random.default_rng(0)
    index = ds.window_index(rng, 3000, K)
    positions, starts, lengths = ds.partner_windows(rng, *index, K)
    assert (positions == index[0]).all() and (lengths >= 1).all() and (lengths <= K).all()
    ends, own_ends = starts + lengths - 1, index[1] + index[2] - 1
    assert (starts == np.maximum(ends - K + 1, 0)).all()  # K-step windows, as window_index
    assert (ends < ds.lengths[positions]).all()
    one, short, long = (positions == p for p in range(3))
    assert (ends[one] == 0).all()  # a one-step episode has no other window
    assert (ends[short] != own_ends[short]).all()  # 6 steps: any other window of it
    assert (np.abs(ends[long] - own_ends[long]) >= K).all()  # 60 steps: a disjoint one
    reach = np.bincount(ends[long], minlength=60)  # every disjoint end is drawn
    assert (reach > 0).all()


def test_gather_reads_the_exact_segment():
    obs, act = _episodes([8, 12])
    ds = TrajectoryDataset(obs, act, episode_ids=[7, 3])
    seg = ds.gather(np.array([ds.position(3)]), np.array([4]), np.array([5]), width=6)
    assert not seg.mask[0, 0] and seg.mask[0, 1:].all()
    assert np.allclose(seg.states[0, 1:], obs[1][4:9])
    assert seg.timesteps[0, 1:].tolist() == [4, 5, 6, 7, 8]


def test_extreme_segments_are_the_best_and_worst_full_windows():
    obs, act = _episodes([3, 9, 12])
    rewards = [np.random.default_rng(k).normal(size=len(o)).astype(np.float32)
               for k, o in enumerate(obs)]
    ds = TrajectoryDataset(obs, act, rewards=rewards)
    sums = {(e, k): float(rewards[e][k:k + 4].sum())
            for e in (1, 2) for k in range(len(obs[e]) - 3)}  # episode 0 is too short
    best, worst = ds.extreme_segments(4)
    for batch, pick in ((best, max), (worst, min)):
        e, k = pick(sums, key=sums.get)
        assert batch.mask.all() and np.allclose(batch.states[0], obs[e][k:k + 4])
        assert batch.timesteps[0].tolist() == list(range(k, k + 4))
    with pytest.raises(OPPOError, match="no episode has 13 steps"):
        ds.extreme_segments(13)


def test_nan_is_rejected_with_its_episode():
    obs, act = _episodes([4, 4])
    obs[1][2, 0] = np.nan
    with pytest.raises(OPPOError, match="NaN or inf.*episode id 1, step 2"):
        TrajectoryDataset(obs, act)


def test_misaligned_episode_is_rejected():
    obs, act = _episodes([4])
    with pytest.raises(OPPOError, match="5 observations but 4 actions"):
        TrajectoryDataset([np.vstack([obs[0], obs[0][:1]])], act)


def test_minari_observations_are_aligned_to_actions(minari_store):
    ep = behaviour_episodes(4, seed=3)
    write_minari("oppo-sb/pointgoal/align-v0", ep["observations"], ep["actions"], ep["rewards"],
                 env="oppo_sb/PointGoal-v0")
    ds = as_trajectory_dataset("minari:oppo-sb/pointgoal/align-v0")
    assert ds.num_steps == sum(len(a) for a in ep["actions"])
    for k in range(4):
        sl = slice(ds.offsets[k], ds.offsets[k + 1])
        assert np.allclose(ds.observations[sl], ep["observations"][k][:-1])
        assert np.allclose(ds.actions[sl], ep["actions"][k])
        assert np.allclose(ds.rewards[sl], ep["rewards"][k])
    assert ds.dataset_id == "oppo-sb/pointgoal/align-v0"
    assert ds.env_spec.id == "oppo_sb/PointGoal-v0"


def test_labels_of_a_whole_minari_dataset_serve_its_filtered_and_split_parts(minari_store):
    import minari

    from oppo_sb import scripted_preferences

    ep = behaviour_episodes(12, seed=4)
    write_minari("oppo-sb/pointgoal/parts-v0", ep["observations"], ep["actions"], ep["rewards"],
                 env="oppo_sb/PointGoal-v0")
    whole_minari = minari.load_dataset("oppo-sb/pointgoal/parts-v0")
    whole = as_trajectory_dataset(whole_minari)
    assert not whole.is_part and whole.whole == (12, whole.num_steps)
    prefs = scripted_preferences(whole, num_queries=200, segment_len=5, seed=0)
    first, _ = minari.split_dataset(whole_minari, sizes=[8, 4], seed=0)
    kept = whole_minari.filter_episodes(lambda e: e.id != 3)
    for part_minari in (first, kept):
        part = as_trajectory_dataset(part_minari)
        assert part.is_part and part.whole == whole.whole
        # the counts are the whole dataset's, so only the missing episodes are named
        with pytest.raises(OPPOError, match=r"is not in the dataset; the dataset is part of "
                           r"one \(\d+ of 12 episodes\): keep the pairs inside it with "
                           r"prefs.within\(dataset\)"):
            prefs.validate(part)
        inside = prefs.within(part)
        inside.validate(part)
        present = set(part.episode_ids.tolist())
        expected = [i in present and j in present
                    for i, j in zip(prefs["episode_id_i"], prefs["episode_id_j"], strict=True)]
        assert 0 < len(inside) == sum(expected) < len(prefs)
        # labels made on a part record the whole dataset, so they serve it too
        scripted_preferences(part, num_queries=20, segment_len=5, seed=1).validate(whole)
        # the preference API takes the Minari objects themselves, as learn does
        assert len(prefs.within(part_minari)) == len(inside)
        scripted_preferences(part_minari, num_queries=20, segment_len=5, seed=1).validate(
            whole_minari)


def test_preference_sets_are_made_and_checked_on_a_minari_dataset(minari_store):
    import minari

    from oppo_sb import PreferenceSet

    ep = behaviour_episodes(6, seed=5)
    write_minari("oppo-sb/pointgoal/direct-v0", ep["observations"], ep["actions"],
                 ep["rewards"], env="oppo_sb/PointGoal-v0")
    data = minari.load_dataset("oppo-sb/pointgoal/direct-v0")
    ids = [e.id for e in data.iterate_episodes()]
    prefs = PreferenceSet.create(ids[:3], [0, 1, 2], ids[3:], [0, 0, 0], 5, [1, 0, 0.5],
                                 dataset=data)
    assert prefs.metadata["dataset_id"] == "oppo-sb/pointgoal/direct-v0"
    assert prefs.metadata["dataset_total_steps"] == sum(len(a) for a in ep["actions"])
    prefs.validate(data)
    prefs.validate("minari:oppo-sb/pointgoal/direct-v0")
    with pytest.raises(OPPOError, match=r"y must hold numbers in \[0, 1\], P\(segment j"):
        PreferenceSet.create(ids[:3], [0, 1, 2], ids[3:], [0, 0, 0], 5, ["j", "i", "="],
                             dataset=data)


def test_missing_dataset_offline_names_the_local_build(minari_store, monkeypatch):
    import minari

    def no_network(*args, **kwargs):
        raise ConnectionError("no network")

    monkeypatch.setattr(minari, "load_dataset", no_network)
    with pytest.raises(OPPOError, match=r"no network: .*oppo-sb datasets build"):
        load_minari("minari:mujoco/hopper/medium-v0")


def test_no_network_is_found_before_the_clients_retries(minari_store, monkeypatch):
    import socket

    import minari

    tried = []

    def unreachable(address, timeout):
        tried.append((address, timeout))
        raise socket.gaierror(-2, "Name or service not known")

    def download(*args, **kwargs):
        raise AssertionError("the remote client was called with no network")

    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    for proxy in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy", "MINARI_REMOTE",
                  "HF_ENDPOINT"):
        monkeypatch.delenv(proxy, raising=False)
    monkeypatch.setattr(socket, "create_connection", unreachable)
    monkeypatch.setattr(minari, "load_dataset", download)
    with pytest.raises(OPPOError, match=r"no network: hf://farama-minari cannot be reached"
                       r", huggingface.co: Name or service not known\); build it locally"):
        load_minari("minari:mujoco/hopper/nothing-v0")
    assert tried == [(("huggingface.co", 443), 5.0)]

    monkeypatch.setenv("HF_ENDPOINT", "https://mirror.example:8443")
    with pytest.raises(OPPOError, match=r", mirror.example: "):
        load_minari("minari:mujoco/hopper/nothing-v0")
    assert tried[-1][0] == ("mirror.example", 8443)
    monkeypatch.setenv("MINARI_REMOTE", "gcp://a-bucket")
    with pytest.raises(OPPOError, match=r"gcp://a-bucket cannot be reached, storage.googleapis"):
        load_minari("minari:mujoco/hopper/nothing-v0")
    assert tried[-1][0] == ("storage.googleapis.com", 443)
    monkeypatch.setenv("MINARI_REMOTE", "s3://elsewhere")  # a kind it does not know: no look
    with pytest.raises(OPPOError, match=r"\(no such remote dataset\)"):
        load_minari("minari:mujoco/hopper/nothing-v0")
    assert len(tried) == 3
    monkeypatch.delenv("MINARI_REMOTE")

    # Behind a proxy only the client can tell: no direct connection is tried.
    monkeypatch.setenv("HTTPS_PROXY", "http://proxy.example:3128")
    monkeypatch.setattr(minari, "load_dataset", lambda *a, **k: "downloaded")
    assert load_minari("minari:mujoco/hopper/nothing-v0") == "downloaded"
    assert len(tried) == 3


class ConnectError(Exception):
    """Named as httpx names its connection failure (not an OSError)."""


def test_a_missing_dataset_of_the_local_namespace_names_its_build_command(minari_store,
                                                                          monkeypatch):
    import minari

    monkeypatch.setattr(minari, "load_dataset", lambda *a, **k: pytest.fail("no download"))
    with pytest.raises(OPPOError, match=r"'oppo-sb/hopper/medium-replay-v0' is not in the local "
                       r"Minari store .*'oppo-sb datasets build hopper-medium-replay'"):
        load_minari("minari:hopper-medium-replay")


@pytest.mark.parametrize("failure, reason", [
    (ConnectError("[Errno -2] Name or service not known"), "no network: "),
    (TimeoutError("timed out"), "no network: "),
    (type("OfflineModeIsEnabled", (ConnectionError,), {})("offline"),
     "downloads are switched off: HF_HUB_OFFLINE is set"),
    (ValueError("Couldn't find the dataset mujoco/hopper/nothing-v0"), "no such remote dataset"),
    (ImportError("No module named 'huggingface_hub'"),
     r"Minari's remote support is not installed: pip install 'minari\[hf\]'"),
])
def test_a_failed_download_says_why(minari_store, monkeypatch, caplog, failure, reason):
    import logging

    import minari

    with contextlib.suppress(ImportError):  # importing it sets its logger's level, as in
        import huggingface_hub.utils.logging  # noqa: F401  (load_minari, so run alone too)
    client = logging.getLogger("huggingface_hub")
    level = client.level

    def download(*args, **kwargs):
        logging.getLogger("huggingface_hub.utils._http").warning("Retrying in 1s [Retry 1/5].")
        try:
            raise failure
        except Exception as exc:  # as Minari wraps its client's errors
            raise RuntimeError("download failed") from exc

    monkeypatch.setattr(minari, "load_dataset", download)
    with pytest.raises(OPPOError, match=f"could not be downloaded \\({reason}"):
        load_minari("minari:mujoco/hopper/nothing-v0")
    assert "Retrying" not in caplog.text  # the client's retries stay off the terminal
    assert client.level == level
