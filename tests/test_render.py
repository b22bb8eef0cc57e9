"""The batch renderer against one ``mujoco.Renderer`` call per image (real EGL rendering, as in the env)."""

import numpy as np
import pytest

from sim_tasks import make_env, render, robot

SIZE = 24


def _differing(a, b):
    """Pixels per image that differ anywhere in RGB: int[worlds]."""
    return (a != b).any(-1).reshape(len(a), -1).sum(-1)


@pytest.fixture(scope="module")
def wipe_frame():
    """Four wipe worlds a few frames after reset, with a different set of visible ink cells in each world."""
    env = make_env("wipe", num_worlds=4, backend="cpu", image_size=SIZE, render=False)
    state, _ = env.reset(3)
    hold = np.zeros((4, 7), np.float32)
    for _ in range(2):
        state, *_ = env.step(state, hold)
    n = state.info["inked"].shape[1]
    info = {"inked": np.ones((4, n), bool),
            "erased": np.arange(n)[None, :] < (np.arange(4)[:, None] * n // 4)}  # world w: w quarters erased

    def hook(model, world):
        env.spec.render_hook(model, env.ids, info, world)

    yield env, state, hook
    env.close()


@pytest.fixture(scope="module")
def reference(wipe_frame):
    env, state, hook = wipe_frame
    r = render.OneByOneRenderer(env.model, 4, SIZE, robot.CAMERAS)
    try:
        yield r.render(state.data, hook)
    finally:
        r.close()


@pytest.mark.parametrize("threads", [1, 3])
def test_batch_renderer_matches_one_call_per_image(wipe_frame, reference, threads):
    env, state, hook = wipe_frame
    rgba_before = env.model.geom_rgba.copy()
    r = render.BatchRenderer(env.model, 4, SIZE, robot.CAMERAS, num_threads=threads)
    try:
        images = r.render(state.data, hook)
        again = r.render(state.data, hook)
    finally:
        r.close()
    assert set(images) == set(robot.CAMERAS)
    for cam in robot.CAMERAS:
        assert images[cam].shape == (4, SIZE, SIZE, 3) and images[cam].dtype == np.uint8
        np.testing.assert_array_equal(images[cam], again[cam])  # deterministic
        # a tile's place in the framebuffer moves at most a few edge pixels (measured: <= 3 of 96^2)
        assert _differing(images[cam], reference[cam]).max() <= 0.02 * SIZE**2, cam
    # the hook acted per world: the head camera sees a different board in every world
    head = images["head"].reshape(4, -1).astype(int)
    assert all(np.abs(head[i] - head[j]).sum() > 0 for i in range(4) for j in range(i + 1, 4))
    # and wrote into the renderer's own model copy, not into the physics model
    np.testing.assert_array_equal(env.model.geom_rgba, rgba_before)


def test_several_passes_when_the_tiles_overflow_the_buffer(wipe_frame, reference, monkeypatch):
    env, state, hook = wipe_frame
    monkeypatch.setattr(render, "MAX_BUFFER_SIDE", 2 * SIZE)  # 2 x 2 tiles per pass: 8 images take 2 passes
    r = render.BatchRenderer(env.model, 4, SIZE, robot.CAMERAS)
    try:
        assert r._shards[0].cols * r._shards[0].rows == 4
        images = r.render(state.data, hook)
    finally:
        r.close()
    for cam in robot.CAMERAS:
        assert _differing(images[cam], reference[cam]).max() <= 0.02 * SIZE**2, cam


def test_tile_grid():
    assert render.tile_grid(100, 32) == (10, 10)
    assert render.tile_grid(2, 96) == (2, 1)
    assert render.tile_grid(7, 96) == (3, 3)
    assert render.tile_grid(10_000, 96, max_side=960) == (10, 10)  # capped: several passes
    with pytest.raises(ValueError, match="image_size=4096"):
        render.tile_grid(1, 4096)


def test_bad_use_raises(wipe_frame):
    env, state, _ = wipe_frame
    with pytest.raises(ValueError, match="camera 'top'"):
        render.BatchRenderer(env.model, 4, SIZE, ("head", "top"))
    with pytest.raises(ValueError, match="num_threads=0"):
        render.BatchRenderer(env.model, 4, SIZE, robot.CAMERAS, num_threads=0)
    r = render.BatchRenderer(env.model, 4, SIZE, robot.CAMERAS)
    with pytest.raises(ValueError, match="3 MjData for a renderer of num_worlds=4"):
        r.render(state.data[:3])
    r.close()
    r.close()  # idempotent
    with pytest.raises(RuntimeError, match="after close"):
        r.render(state.data)


def test_env_images_come_from_the_batch_renderer():
    """The env's observations are its worlds' images in world order, with the task's per-world visuals."""
    env = make_env("wipe", num_worlds=4, backend="cpu", image_size=SIZE, num_threads=2)
    try:
        state, obs = env.reset(5)
        assert isinstance(env._renderer, render.BatchRenderer) and len(env._renderer._shards) == 2

        def hook(model, world):
            env.spec.render_hook(model, env.ids, state.info, world)
        ref = render.OneByOneRenderer(env.model, 4, SIZE, robot.CAMERAS)
        try:
            expected = ref.render(state.data, hook)
        finally:
            ref.close()
        for cam in robot.CAMERAS:
            assert _differing(obs["images"][cam], expected[cam]).max() <= 0.02 * SIZE**2, cam
            # the worlds differ (reset randomizes each), so a world-order mix-up would not pass the check above
            assert not np.array_equal(obs["images"][cam][0], obs["images"][cam][1])
    finally:
        env.close()
