"""Batched offscreen rendering of many worlds with MuJoCo's OpenGL renderer.

Per frame, every world is rendered from every camera into its own viewport ("tile") of one large offscreen
framebuffer, and the pixels are read back once per pass, where :class:`mujoco.Renderer` reads back (and so waits
for) every image on its own. With EGL on Mesa llvmpipe (a CPU-only machine) that is 1.3-1.8x faster per frame at
50 worlds, the same at one world (``experiments/results/render_cpu/``). A tile's place in the framebuffer moves
the rasterizer's coverage of a few edge pixels: at most 4 of a 96 x 96 image differ from ``mujoco.Renderer``'s.

``num_threads > 1`` splits the worlds into contiguous shards, each with its own thread, GL context, scene and model
copy: MuJoCo's render calls release the GIL, and a task's ``render_hook`` writes per-world visuals (geom colours)
into the model, so shards cannot share one.
"""

from __future__ import annotations

import copy
import math
import os
import queue
import threading
import weakref
from concurrent.futures import Future
from typing import Any, Callable, Sequence

import numpy as np

# the offscreen buffer's largest side, in pixels: 2048^2 RGB + depth is ~28 MB per shard (the scenes render without
# multisampling), far below every GL's maximum renderbuffer size (llvmpipe 16384), and holds 4096 tiles of 32 px
# or 441 of 96 px per read-back
MAX_BUFFER_SIDE = 2048


def tile_grid(num_tiles: int, tile: int, max_side: int | None = None) -> tuple[int, int]:
    """Columns and rows of one pass's tile grid: as square as ``num_tiles`` allows, at most ``max_side`` pixels per
    side (default :data:`MAX_BUFFER_SIDE`; more tiles than fit take several passes)."""
    max_side = MAX_BUFFER_SIDE if max_side is None else max_side
    if tile > max_side:
        raise ValueError(f"image_size={tile} exceeds the offscreen buffer side {max_side}")
    per_side = max_side // tile
    cols = min(per_side, math.ceil(math.sqrt(num_tiles)))
    rows = min(per_side, math.ceil(num_tiles / cols))
    return cols, rows


class _Shard:
    """One thread's GL context, scene and model copy; every call runs on the shard's own thread (an EGL context is
    current in one thread only)."""

    def __init__(self, model, image_size: int, num_tiles: int, hide_site_groups: bool):
        import mujoco

        self.mujoco = mujoco
        self.size = image_size
        self.cols, self.rows = tile_grid(num_tiles, image_size)
        self.model = copy.copy(model)  # a render_hook's per-world colours stay in this shard's copy
        self.model.vis.global_.offwidth = self.cols * image_size
        self.model.vis.global_.offheight = self.rows * image_size
        self.gl = mujoco.GLContext(self.cols * image_size, self.rows * image_size)
        self.gl.make_current()
        self.con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.scene = mujoco.MjvScene(self.model, maxgeom=10000)
        self.option = mujoco.MjvOption()
        if hide_site_groups:
            self.option.sitegroup[:] = 0
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.perturb = mujoco.MjvPerturb()
        self.pixels = np.empty((self.rows * image_size, self.cols * image_size, 3), np.uint8)

    def render(self, datas: Sequence[Any], worlds: range, camera_ids: Sequence[int], hook, out: list[np.ndarray]):
        mj, s = self.mujoco, self.size
        per_pass = self.cols * self.rows
        tiles = [(i, c) for i in worlds for c in range(len(camera_ids))]
        for start in range(0, len(tiles), per_pass):
            batch = tiles[start:start + per_pass]
            last_world = None
            for k, (i, c) in enumerate(batch):
                if hook is not None and i != last_world:
                    hook(self.model, i)
                    last_world = i
                self.camera.fixedcamid = camera_ids[c]
                mj.mjv_updateScene(self.model, datas[i], self.option, self.perturb, self.camera,
                                   mj.mjtCatBit.mjCAT_ALL, self.scene)
                mj.mjr_render(mj.MjrRect((k % self.cols) * s, (k // self.cols) * s, s, s), self.scene, self.con)
            used_rows = math.ceil(len(batch) / self.cols)
            view = self.pixels[:used_rows * s]
            mj.mjr_readPixels(view, None, mj.MjrRect(0, 0, self.cols * s, used_rows * s), self.con)
            for k, (i, c) in enumerate(batch):
                r, x = (k // self.cols) * s, (k % self.cols) * s
                out[c][i] = view[r:r + s, x:x + s][::-1]  # OpenGL's rows run bottom-up

    def close(self):
        self.con.free()
        self.gl.free()


class BatchRenderer:
    """Render ``num_worlds`` worlds from ``cameras`` at ``image_size`` x ``image_size`` (see module docstring).

    ``hook(model, world)`` is called before a world's images with the shard's model copy, for per-world visuals.
    ``hide_sites`` hides every site group (e.g. the F/T sensor marker) as the training images do.
    """

    def __init__(self, model, num_worlds: int, image_size: int, cameras: Sequence[str], *, num_threads: int = 1,
                 hide_sites: bool = True):
        import mujoco

        if num_threads < 1:
            raise ValueError(f"num_threads={num_threads} must be >= 1")
        os.environ.setdefault("MUJOCO_GL", "egl")
        self.num_worlds = num_worlds
        self.image_size = image_size
        self.cameras = tuple(cameras)
        self.camera_ids = []
        for name in self.cameras:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cid < 0:
                raise ValueError(f"camera {name!r} is not in the model")
            self.camera_ids.append(cid)
        n = min(num_threads, num_worlds)
        bounds = np.linspace(0, num_worlds, n + 1).round().astype(int)
        self._worlds = [range(bounds[k], bounds[k + 1]) for k in range(n)]
        # one thread per shard pins each GL context to the thread that created it
        self._threads = [_Worker(f"render{k}") for k in range(n)]
        self._shards = [t.submit(_Shard, model, image_size, len(w) * len(self.cameras), hide_sites).result()
                        for t, w in zip(self._threads, self._worlds)]
        # freed at interpreter exit too, before the modules the GL teardown needs are gone; a finalizer runs once
        self._free = weakref.finalize(self, _free, self._threads, self._shards)

    def render(self, datas: Sequence[Any], hook: Callable[[Any, int], None] | None = None) -> dict[str, np.ndarray]:
        """Images of every world: ``{camera: uint8[num_worlds, image_size, image_size, 3]}``."""
        if not self._free.alive:
            raise RuntimeError("BatchRenderer.render after close()")
        if len(datas) != self.num_worlds:
            raise ValueError(f"datas: {len(datas)} MjData for a renderer of num_worlds={self.num_worlds}")
        s = self.image_size
        out = [np.empty((self.num_worlds, s, s, 3), np.uint8) for _ in self.cameras]
        jobs = [t.submit(sh.render, datas, w, self.camera_ids, hook, out)
                for t, sh, w in zip(self._threads, self._shards, self._worlds)]
        for j in jobs:
            j.result()
        return dict(zip(self.cameras, out))

    def close(self):
        """Free the GL contexts and threads (idempotent)."""
        self._free()


class _Worker:
    """A daemon thread running submitted calls in order. Not a ThreadPoolExecutor: those stop at interpreter exit
    before ``weakref.finalize`` runs, and a GL context can only be freed from its own thread."""

    def __init__(self, name: str):
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        threading.Thread(target=self._run, name=name, daemon=True).start()

    def _run(self):
        while (job := self._jobs.get()) is not None:
            future, fn, args = job
            if future.set_running_or_notify_cancel():
                try:
                    future.set_result(fn(*args))
                except BaseException as e:  # re-raised in the caller by Future.result()
                    future.set_exception(e)

    def submit(self, fn, *args) -> Future:
        future: Future = Future()
        self._jobs.put((future, fn, args))
        return future

    def stop(self):
        self._jobs.put(None)


def _free(threads, shards):
    for t, sh in zip(threads, shards):
        try:
            t.submit(sh.close).result()
        finally:
            t.stop()



class OneByOneRenderer:
    """The reference path: one :class:`mujoco.Renderer` call per image (what :class:`BatchRenderer` replaced; kept
    for the equivalence tests and ``sim_tasks.bench_render``). Same interface, except that ``hook`` writes into
    ``model`` itself."""

    def __init__(self, model, num_worlds: int, image_size: int, cameras: Sequence[str], *, hide_sites: bool = True):
        import mujoco

        os.environ.setdefault("MUJOCO_GL", "egl")
        self.model, self.num_worlds, self.image_size, self.cameras = model, num_worlds, image_size, tuple(cameras)
        self._renderer = mujoco.Renderer(model, image_size, image_size)
        self._option = mujoco.MjvOption()
        if hide_sites:
            self._option.sitegroup[:] = 0

    def render(self, datas: Sequence[Any], hook: Callable[[Any, int], None] | None = None) -> dict[str, np.ndarray]:
        """Images of every world: ``{camera: uint8[num_worlds, image_size, image_size, 3]}``."""
        s = self.image_size
        out = {c: np.empty((len(datas), s, s, 3), np.uint8) for c in self.cameras}
        for i, d in enumerate(datas):
            if hook is not None:
                hook(self.model, i)
            for c in self.cameras:
                self._renderer.update_scene(d, camera=c, scene_option=self._option)
                out[c][i] = self._renderer.render()
        return out

    def close(self):
        self._renderer.close()
