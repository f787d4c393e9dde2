"""The plastering batch: per-world seeding, every mode end to end, the closed inner loop's dynamics."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import envs
import knife_net as kn

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _run(cell, seeds, seconds, **kw):
    b = envs.PlasterBatch(cell, len(seeds), "cpu", seeds=torch.as_tensor(seeds), **kw)
    return b, b.run(seconds)


def test_world_of_a_batch_equals_a_single_world_run():
    cell = envs.PlasterConfig(estimator="oracle", duration_s=0.6)
    _, batch = _run(cell, [4, 5, 6], 0.6)
    _, one = _run(cell, [5], 0.6)
    for k in ("incl", "incl_est", "normal_n", "tip_s"):
        np.testing.assert_allclose(batch["log"][k][:, 1].numpy(), one["log"][k][:, 0].numpy(), rtol=0, atol=1e-9,
                                   err_msg=k)  # fmt: skip
    other = batch["log"]["incl_est"][:, 0] - batch["log"]["incl_est"][:, 1]
    assert float(other.abs().max()) > 1e-3, "different seeds must draw different estimator noise"


@pytest.mark.parametrize(
    "mode",
    [
        dict(estimator="truth"),
        dict(estimator="oracle"),
        dict(estimator="oracle", force_control=True),
        dict(estimator="truth", open_loop=True, initial_error_deg=0.0),
    ],
    ids=["truth", "oracle", "oracle-force", "open-loop"],
)
def test_the_loop_runs_two_seconds_in_every_mode(mode):
    cell = envs.PlasterConfig(duration_s=2.0, step_time_s=(50.0, 50.0), **mode)
    b, r = _run(cell, [0, 1], 2.0)
    incl = r["log"]["incl"].numpy()
    assert np.isfinite(incl).all() and not bool(r["per_world"]["unstable"].any())
    assert float(r["per_world"]["contact_losses"].max()) == 0
    start = incl[0] - cell.inclination_deg
    end = incl[-50:].mean(0) - cell.inclination_deg
    if cell.open_loop:  # no step in these 2 s: the open loop stays where it started, on the reference
        assert np.all(np.abs(end) < 1.0) and np.all(np.abs(start) < 1.0)
    elif cell.force_control:  # the slow force loop (≈ 1.6 s): the error shrinks, the blade stays loaded
        assert np.all(np.abs(end) < np.abs(start)), (start, end)
        f = r["log"]["normal_n"].numpy()
        assert f.min() > 0.25 * cell.target_force_n and f.max() < 3 * cell.target_force_n, (f.min(), f.max())
    else:  # from 5° below the reference to within 1° of it
        np.testing.assert_allclose(start, -cell.initial_error_deg, atol=0.3)
        assert np.all(np.abs(end) < 1.0), end


def test_the_loop_runs_with_rendering_and_a_tiny_estimator():
    """cnn mode: KnifeStream renders the blade under the contact load at 30 Hz, the estimator reads the frames."""
    pre = kn.PreprocessParams(input_size=64)
    net = kn.KnifeNet(kn.ModelConfig(width_mult=0.35, head=(16,), trainable="all")).eval()
    ranges = kn.KnifeStream("target", batch=1, device="cpu").label_ranges()
    est = kn.KnifeEstimator(net, pre, ranges, device="cpu")
    cell = envs.PlasterConfig(estimator="cnn", duration_s=2.0, step_time_s=(50.0, 50.0))
    stream = kn.KnifeStream("target", batch=1, device="cpu", seed=3)
    b, r = _run(cell, [0], 2.0, estimator=est, stream=stream)
    assert np.isfinite(r["log"]["incl"].numpy()).all()
    frames = stream.render_loads(b._load_m())
    assert frames.shape == (1, 84, 128, 3) and frames.dtype == torch.uint8 and int(frames.float().std()) > 5


def test_the_rotational_preset_gives_the_thesis_inner_loop():
    """``cfw plaster identify``: ω_n and ζ of the closed inner loop within ±20 % of Eq 6.18's 15.25 rad/s, 0.79."""
    from train.experiments import _plaster_design

    r = _plaster_design.identify(envs.PlasterConfig(), "cpu")
    assert abs(r["omega_n"] / 15.25 - 1) <= 0.2 and abs(r["zeta"] / 0.79 - 1) <= 0.2, r
    y, u = np.asarray(r["y"]), np.asarray(r["u"])
    assert r["rms"] < 0.03 * np.abs(u).max(), "the second-order fit explains the response"
    assert 0.5 < r["gain"] < 2.0 and np.abs(y[-20:].mean() - r["gain"] * u[-1]) < 0.05 * np.abs(u[-1])


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="estimator"):
        envs.PlasterConfig(estimator="magic").validate()
    with pytest.raises(ValueError, match="latency_frames"):
        dataclasses.replace(envs.PlasterConfig(), latency_frames=(2.0, 1.0)).validate()


def test_gymnasium_vector_env_and_wrappers():
    """``cfw/Plastering-v0``: NumPy outputs in the spaces, RecordEpisodeStatistics equals a NumPy recount."""
    import gymnasium as gym

    env = gym.make_vec("cfw/Plastering-v0", num_envs=2, vectorization_mode="vector_entry_point", max_episode_steps=3)
    env = gym.wrappers.vector.RecordEpisodeStatistics(env)
    obs, _ = env.reset(seed=7)
    assert obs.shape == (2, 7) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    total = np.zeros(2)
    for k in range(3):
        obs, r, term, trunc, info = env.step(np.zeros((2, 1), np.float32))
        total += r
        assert trunc.all() == (k == 2) and not term.any()
    np.testing.assert_allclose(info["episode"]["r"], total, rtol=1e-6)
    np.testing.assert_array_equal(info["episode"]["l"], [3, 3])
    assert np.all(total < 0) and np.all(total > -30), "minus the inclination error in degrees per step"
    with pytest.raises(ValueError, match="action_mode"):
        envs.PlasteringVectorEnv(1, action_mode="torque")


def test_plaster_rerun_recording_holds_the_logged_series(tmp_path):
    pytest.importorskip("rerun")
    from cfw_learn import viz
    from train.experiments import plastering

    rng = np.random.default_rng(3)
    lg = {k: rng.normal(size=(7, 2)) for k in ("incl", "incl_est", "normal_n")}
    path = tmp_path / "p.rrd"
    plastering._rerun({"truth": {"log": lg}}, path)
    for ent, key in (("truth/inclination/true", "incl"), ("truth/force", "normal_n")):
        got = viz.read_component(path, ent, "Scalars:scalars", timeline="t")
        np.testing.assert_allclose(np.concatenate(got), lg[key][:, 0], rtol=0, atol=1e-12)


def test_cnn_mode_is_left_out_with_a_note_while_no_checkpoint_ships():
    from train.experiments.plastering import runnable_modes

    try:
        kn.pretrained_checkpoint()
        pytest.skip("this checkout ships a checkpoint")
    except FileNotFoundError:
        pass
    modes, note = runnable_modes(("cnn", "oracle", "open_loop"), "pretrained")
    assert modes == ["oracle", "open_loop"] and "cnn" in note and "checkpoint=PATH" in note
    assert runnable_modes(("cnn",), "pretrained") == (["cnn"], ""), "alone, cnn stays (its error names the command)"
    assert runnable_modes(("cnn", "oracle"), "my.pt") == (["cnn", "oracle"], ""), "an explicit checkpoint is kept"
