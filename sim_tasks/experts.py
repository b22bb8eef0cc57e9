"""Force-aware scripted experts (privileged simulator state allowed) used to collect demonstrations.

``make_expert(task)`` returns an :class:`Expert`: ``es = expert.init(env, state, seed)`` then
``action, es = expert(obs, es, env.privileged(state))`` each step; ``es["done"]`` (bool [B]) turns True when the
expert has finished (e.g. released the part and retreated). Each expert is a per-world phase machine whose
transitions are triggered by the measured (noisy, compensated) F/T signal, e.g. "contact" = fz above a threshold,
and whose pressing phases regulate the normal force with an admittance law ``dz = k (fz - F_des)``. Natural
variety comes from per-episode speed factors, perception noise on the part pose and the search directions.
"""

from __future__ import annotations

import numpy as np

from sim_tasks import robot
from sim_tasks.tasks import gear as gear_task


def _mean_force(obs) -> np.ndarray:
    f, n = obs["force"], obs["force_count"]
    out = np.zeros((f.shape[0], 6))
    for i in range(f.shape[0]):
        out[i] = f[i, : max(int(n[i]), 1)].mean(0)
    return out


def _step_toward(cur, goal, gain, limit):
    return np.clip(gain * (goal - cur), -limit, limit)


class Expert:
    """Base class: holds per-world phase machines."""

    task = ""

    def init(self, env, state, seed: int = 0) -> dict:
        b = env.num_worlds
        rng = np.random.default_rng([seed, 77])
        return {"rng": rng, "phase": ["start"] * b, "t": np.zeros(b, int), "done": np.zeros(b, bool),
                "hold": np.zeros(b, int), "speed": rng.uniform(0.7, 1.0, size=b),
                **self._init_extra(env, state, rng)}

    def _init_extra(self, env, state, rng) -> dict:
        return {}

    def _set(self, es, i, phase):
        """Move world ``i`` to ``phase`` and restart its hold counter (``hold``: frames spent in the phase)."""
        es["phase"][i] = phase
        es["hold"][i] = 0

    def __call__(self, obs, es, priv):
        b = obs["state"].shape[0]
        action = np.zeros((b, 7), np.float32)
        f = _mean_force(obs)
        for i in range(b):
            action[i] = self._act(i, obs, es, priv, f[i])
            es["t"][i] += 1
        return action, es


class GearExpert(Expert):
    """Align over the pillar (noisy estimate), descend, spiral-search if resting on the pillar top, yaw-search
    under a light regulated force if the teeth block, press to seat, release, retreat."""

    task = "gear"

    def _init_extra(self, env, state, rng):
        b = env.num_worlds
        return {"est_noise": rng.normal(0, 0.0015, size=(b, 2)), "yaw_dir": rng.choice([-1.0, 1.0], size=b),
                "yaw_acc": np.zeros(b), "theta": np.zeros(b), "center": np.zeros((b, 2)), "h0": np.zeros(b),
                "f_des": rng.uniform(2.0, 3.5, size=b)}

    def _act(self, i, obs, es, priv, f):
        ee = priv["ee_pose"][i]
        gpos = priv["gear_pos"][i]
        base = priv["base_pos"][i]
        plate = base[2] + gear_task.PLATE_TOP
        h = gpos[2] - plate  # gear bottom above the plate
        off = gpos[:2] - ee[:2]  # gear centre relative to the EE (in-hand offset incl. tilt)
        est = base[:2] + es["est_noise"][i]
        sp = es["speed"][i]
        a = np.zeros(7)
        a[6] = 0.034
        fz = f[2]
        cy, sy = np.cos(ee[5]), np.sin(ee[5])
        fxy = np.array([cy * f[0] - sy * f[1], sy * f[0] + cy * f[1]])  # lateral contact force, world frame
        comply = np.clip(0.0003 * fxy, -0.001, 0.001)  # admittance: yield to lateral contact forces
        ph = es["phase"][i]
        es["hold"][i] += 1
        rp = _step_toward(ee[3:5], 0.0, 0.3, 0.03)
        a[3:5] = rp
        if ph == "start":
            self._set(es, i, "align")
            ph = "align"
        if ph == "align":
            goal_z = gear_task.PILLAR_TOP + 0.008 + 0.004 * sp
            a[:2] = _step_toward(ee[:2] + off, est, 0.25 * sp, 0.008 * sp)
            a[2] = _step_toward(h, goal_z, 0.25 * sp, 0.008 * sp)
            if np.abs(ee[:2] + off - est).max() < 0.0006 and abs(h - goal_z) < 0.002 and np.abs(ee[3:5]).max() < 0.01:
                self._set(es, i, "descend")
        elif ph == "descend":
            a[:2] = _step_toward(ee[:2] + off, est, 0.2, 0.001) + comply
            a[2] = -0.0025 * sp if h > gear_task.PILLAR_TOP - 0.01 + 0.006 else -0.0012 * sp
            if fz > 2.5 or es["hold"][i] > 120:
                if h > gear_task.PILLAR_TOP - 0.01 - 0.006:
                    es["center"][i] = ee[:2] + off
                    es["h0"][i] = h
                    es["theta"][i] = 0.0
                    self._set(es, i, "spiral")
                elif h > 0.004:
                    self._set(es, i, "yaw_search")
                else:
                    self._set(es, i, "seat")
        elif ph == "spiral":
            # compliant spiral search around the contact point while regulating the normal force
            es["theta"][i] += 0.35
            th = es["theta"][i]
            r = 0.0005 * th / (2 * np.pi)
            goal = es["center"][i] + r * np.array([np.cos(th), np.sin(th)])
            a[:2] = _step_toward(ee[:2] + off, goal, 0.6, 0.002) + comply
            a[2] = np.clip(0.0003 * (fz - es["f_des"][i]), -0.0015, 0.0015)
            if h < es["h0"][i] - 0.002:  # the hub dropped over the pillar
                est[:] = ee[:2] + off
                es["est_noise"][i] = est - base[:2]
                self._set(es, i, "descend")
            elif es["hold"][i] > 150:  # lost: back off and retry from a fresh estimate
                es["est_noise"][i] = es["rng"].normal(0, 0.0008, size=2)
                self._set(es, i, "align")
        elif ph == "yaw_search":
            a[:2] = comply  # the pillar centres the hub; only yield to lateral forces
            a[2] = np.clip(0.0003 * (fz - es["f_des"][i]), -0.0015, 0.0015)
            step = 0.02 * es["yaw_dir"][i] * (0.8 + 0.4 * sp)
            a[5] = step
            es["yaw_acc"][i] += step
            if abs(es["yaw_acc"][i]) > np.deg2rad(66):  # one full tooth pitch searched: turn around
                es["yaw_dir"][i] *= -1
                es["yaw_acc"][i] = 0.0
            if h < 0.0065:  # dropped below the tooth-on-tooth height: the teeth are in mesh
                self._set(es, i, "seat")
        elif ph == "seat":
            a[:2] = comply
            a[2] = np.clip(0.0003 * (fz - 5.0), -0.0015, 0.0015)
            if h < 0.0012 and es["hold"][i] > 6:
                self._set(es, i, "release")
            elif es["hold"][i] > 60:
                self._set(es, i, "yaw_search")
        elif ph == "release":
            a[6] = robot.MAX_GRIPPER_WIDTH
            if es["hold"][i] > 8:
                self._set(es, i, "retreat")
        elif ph == "retreat":
            a[6] = robot.MAX_GRIPPER_WIDTH
            a[2] = 0.005
            if es["hold"][i] > 10:
                es["done"][i] = True
        return a


class UsbExpert(Expert):
    """Align the plug over the (noisily estimated) port with the port's yaw, descend until contact, compliant spiral
    search under a regulated normal force until the tip drops into the slot, press to full depth, release."""

    task = "usb"

    def _init_extra(self, env, state, rng):
        b = env.num_worlds
        return {"est_noise": rng.normal(0, 0.0009, size=(b, 2)), "yaw_noise": rng.normal(0, np.deg2rad(0.15), b),
                "theta": np.zeros(b), "center": np.zeros((b, 2)), "h0": np.zeros(b),
                "f_des": rng.uniform(2.0, 3.5, size=b), "progress": np.zeros(b)}

    def _act(self, i, obs, es, priv, f):
        from sim_tasks.tasks import usb as usb_task

        ee = priv["ee_pose"][i]
        port = priv["port_pos"][i]
        tip = priv["tip_local"][i]
        h = tip[2] - usb_task.PORT_TOP  # tip height above the slot opening
        off = priv["plug_pos"][i][:2] - ee[:2]
        est = port[:2] + es["est_noise"][i]
        # the plug is symmetric under 180 deg: aim for the nearer of the two slot orientations
        yaw_goal = priv["port_yaw"][i] + es["yaw_noise"][i]
        dyaw = (yaw_goal - priv["plug_yaw"][i] + np.pi / 2) % np.pi - np.pi / 2
        sp = es["speed"][i]
        fz = f[2]
        cy, sy = np.cos(ee[5]), np.sin(ee[5])
        fxy = np.array([cy * f[0] - sy * f[1], sy * f[0] + cy * f[1]])
        comply = np.clip(0.0003 * fxy, -0.001, 0.001)
        a = np.zeros(7)
        a[6] = 0.02
        a[3:5] = _step_toward(ee[3:5], 0.0, 0.3, 0.03)
        a[5] = np.clip(0.3 * dyaw, -0.04, 0.04)
        ph = es["phase"][i]
        es["hold"][i] += 1
        if ph == "start":
            self._set(es, i, "align")
            ph = "align"
        if ph == "align":
            goal_h = 0.006 + 0.006 * sp
            a[:2] = _step_toward(ee[:2] + off, est, 0.25 * sp, 0.008 * sp)
            a[2] = _step_toward(h, goal_h, 0.25 * sp, 0.008 * sp)
            if (np.abs(ee[:2] + off - est).max() < 0.0004 and abs(h - goal_h) < 0.002 and abs(dyaw) < 0.004
                    and np.abs(ee[3:5]).max() < 0.006):
                self._set(es, i, "descend")
        elif ph == "descend":
            a[:2] = _step_toward(ee[:2] + off, est, 0.2, 0.001) + comply
            a[2] = -0.002 * sp if h > 0.004 else -0.0008
            if fz > 2.0 or es["hold"][i] > 100:
                es["center"][i] = ee[:2] + off
                es["theta"][i] = 0.0
                es["h0"][i] = h
                self._set(es, i, "insert" if h < -0.002 else "spiral")
        elif ph == "spiral":
            es["theta"][i] += 0.3
            th = es["theta"][i]
            r = 0.0003 * th / (2 * np.pi)
            goal = es["center"][i] + r * np.array([np.cos(th), np.sin(th)])
            a[:2] = _step_toward(ee[:2] + off, goal, 0.6, 0.0015) + 0.5 * comply
            a[2] = np.clip(0.0003 * (fz - es["f_des"][i]), -0.0012, 0.0012)
            if h < es["h0"][i] - 0.0015:  # the tip dropped into the slot
                self._set(es, i, "insert")
            elif es["hold"][i] > 200:
                es["est_noise"][i] = es["rng"].normal(0, 0.0005, size=2)
                self._set(es, i, "align")
        elif ph == "insert":
            a[:2] = comply
            a[2] = np.clip(0.0003 * (fz - 6.0), -0.0015, 0.0015)
            if tip[2] < usb_task.PORT_TOP - usb_task.DEPTH + 0.0005:
                self._set(es, i, "settle")
            elif es["hold"][i] > 120:  # jammed: back off and search again
                self._set(es, i, "align")
        elif ph == "settle":
            a[:2] = comply
            a[2] = np.clip(0.0003 * (fz - 4.0), -0.0015, 0.0015)
            if es["hold"][i] > 5:
                self._set(es, i, "release")
        elif ph == "release":
            a[5] = 0.0
            a[6] = robot.MAX_GRIPPER_WIDTH
            if es["hold"][i] > 8:
                self._set(es, i, "retreat")
        elif ph == "retreat":
            a[5] = 0.0
            a[6] = robot.MAX_GRIPPER_WIDTH
            a[2] = 0.005
            if es["hold"][i] > 10:
                es["done"][i] = True
        return a


class BoxExpert(Expert):
    """Get behind the box's back face, push it over its front edge with a force-regulated lead angle (pushing
    harder raises the tilt rate; the normal force is kept in a band to neither crush nor lose the box), stop
    once past the balance point and back away."""

    task = "box"

    def _init_extra(self, env, state, rng):
        from sim_tasks.tasks import box as box_task

        b = env.num_worlds
        hx, hy, hz = box_task.box_half(env.variant)
        return {"pen": np.full(b, -0.004), "lead": np.deg2rad(rng.uniform(0.5, 1.5, size=b)),
                "f_des": rng.uniform(3.0, 5.0, size=b), "s": rng.uniform(0.55, 0.8, size=b) * 2 * hz,
                "y_off": rng.uniform(-0.4, 0.4, size=b) * hy, "stop_tilt": np.deg2rad(rng.uniform(75, 79, size=b)),
                "half": (hx, hy, hz), "retreat_goal": np.zeros((b, 3))}

    def _act(self, i, obs, es, priv, f):
        from sim_tasks.tasks import box as box_task

        hx, hy, hz = es["half"]
        ee = priv["ee_pose"][i]
        lip = priv["lip_pos"][i]
        psi = priv["lip_yaw"][i]
        th = priv["box_tilt"][i]
        c, s_ = np.cos(psi), np.sin(psi)
        R = box_task.PUSHER_R

        def world(xl, zl):  # lip frame (x toward the lip, z up) -> EE target position
            return np.array([lip[0] + c * xl - s_ * es["y_off"][i], lip[1] + s_ * xl + c * es["y_off"][i],
                             zl - box_task.PUSHER_Z])

        def face(theta, back):  # pusher centre on the rotated back face, ``back`` metres off the face
            x0, z0 = -2 * hx, es["s"][i]
            px = x0 * np.cos(theta) + z0 * np.sin(theta)
            pz = -x0 * np.sin(theta) + z0 * np.cos(theta)
            nx, nz = -np.cos(theta), np.sin(theta)
            return world(px + nx * (R + back), pz + nz * (R + back))

        fmag = np.linalg.norm(f[:3])
        sp = es["speed"][i]
        a = np.zeros(7)
        a[3:5] = _step_toward(ee[3:5], 0.0, 0.3, 0.03)
        a[5] = np.clip(0.3 * ((psi - ee[5] + np.pi) % (2 * np.pi) - np.pi), -0.04, 0.04)
        ph = es["phase"][i]
        es["hold"][i] += 1
        if ph == "start":
            self._set(es, i, "above")
            ph = "above"
        if ph == "above":
            goal = face(0.0, 0.02)
            goal[2] = max(goal[2], 2 * hz + 0.04 - box_task.PUSHER_Z)
            a[:3] = _step_toward(ee[:3], goal, 0.3 * sp, 0.008 * sp)
            if np.abs(ee[:3] - goal).max() < 0.002:
                self._set(es, i, "lower")
        elif ph == "lower":
            goal = face(0.0, 0.015)
            a[:3] = _step_toward(ee[:3], goal, 0.3 * sp, 0.006 * sp)
            if np.abs(ee[:3] - goal).max() < 0.0015:
                self._set(es, i, "push")
        elif ph == "push":
            # force-aware lead: rotate the pushing point ahead of the face faster while the contact force is low,
            # back off the lead when it rises above the band (crushing) — keeps the push between slip and damage
            if fmag > es["f_des"][i] + 3.0:
                es["lead"][i] -= 0.004
            elif fmag < es["f_des"][i] - 1.0:
                es["lead"][i] += 0.0015
            es["lead"][i] = np.clip(es["lead"][i], 0.005, 0.08)
            goal = face(th + es["lead"][i], -0.0015)
            # servo the controller *target* (not the measured pose): the contact force is then stiffness x
            # (target - contact) and cannot wind up while the box resists
            a[:3] = _step_toward(priv["target"][i][:3], goal, 0.5, 0.003)
            if th > es["stop_tilt"][i] or es["hold"][i] > 220:
                # past the balance point: gravity finishes the flip; back off along the face normal (goal frozen)
                es["retreat_goal"][i] = face(th, 0.03) + np.array([0.0, 0.0, 0.03])
                self._set(es, i, "retreat")
        elif ph == "retreat":
            a[:3] = _step_toward(ee[:3], es["retreat_goal"][i], 0.3, 0.006)
            if es["hold"][i] > 25:
                es["done"][i] = True
        return a


class WipeExpert(Expert):
    """Boustrophedon wiping over the ink grid with the normal force regulated inside the erase band (admittance on
    the F/T fz), then targeted strokes over any cell left (privileged ink map), lift when >= 90 % are gone."""

    task = "wipe"

    def _init_extra(self, env, state, rng):
        from sim_tasks.tasks import wipe as wipe_task

        b = env.num_worlds
        centers, cell, _ = wipe_task.grid(env.variant)
        ymax = centers[:, 1].max() + cell / 2
        npass = int(np.ceil(2 * ymax / 0.04))
        ys = np.linspace(-ymax + 0.015, ymax - 0.015, npass) if npass > 1 else np.zeros(1)
        xmax = centers[:, 0].max() + 0.01
        waypoints = []
        for k, y in enumerate(ys):
            xa, xb = (-xmax, xmax) if k % 2 == 0 else (xmax, -xmax)
            waypoints += [(xa, y), (xb, y)]
        return {"wp": [list(waypoints) for _ in range(b)], "k": np.zeros(b, int),
                "f_des": rng.uniform(5.0, 9.0, size=b), "est_noise": rng.normal(0, 0.002, size=(b, 2)),
                "v": rng.uniform(0.004, 0.006, size=b), "cells": centers}

    def _act(self, i, obs, es, priv, f):
        from sim_tasks.tasks import wipe as wipe_task

        ee = priv["ee_pose"][i]
        bpos, byaw = priv["board_pos"][i], priv["board_yaw"][i]
        c, s_ = np.cos(byaw), np.sin(byaw)
        rot = np.array([[c, -s_], [s_, c]])
        eraser_w = priv["eraser_pos"][i][:2]
        h = priv["eraser_bottom"][i] - wipe_task.BOARD_TOP
        info = priv["info"]
        fz = f[2]

        def to_world(pl):
            return bpos[:2] + es["est_noise"][i] + rot @ np.asarray(pl)

        a = np.zeros(7)
        a[6] = 0.03
        a[3:5] = _step_toward(ee[3:5], 0.0, 0.3, 0.03)
        a[5] = np.clip(0.3 * ((byaw - ee[5] + np.pi) % (2 * np.pi) - np.pi), -0.04, 0.04)
        ph = es["phase"][i]
        es["hold"][i] += 1
        frac = float(np.asarray(info.get("erased_fraction", np.zeros(len(ee))))[i]) if "erased_fraction" in info else 0.0
        if ph == "start":
            self._set(es, i, "align")
            ph = "align"
        if ph == "align":
            goal = to_world(es["wp"][i][0])
            a[:2] = _step_toward(eraser_w, goal, 0.3 * es["speed"][i], 0.008)
            a[2] = _step_toward(h, 0.01, 0.3, 0.008)
            if np.abs(eraser_w - goal).max() < 0.002 and abs(h - 0.01) < 0.003:
                self._set(es, i, "descend")
        elif ph == "descend":
            a[2] = -0.002 if h > 0.004 else -0.0006  # slow touchdown: no impact spike
            if fz > 1.5:
                self._set(es, i, "wipe")
        elif ph in ("wipe", "touchup"):
            a[2] = np.clip(0.0003 * (fz - es["f_des"][i]), -0.0015, 0.0015)  # force regulation (admittance)
            if frac >= wipe_task.SUCCESS_FRACTION + 0.02 or (frac >= wipe_task.SUCCESS_FRACTION and ph == "touchup"):
                self._set(es, i, "lift")
            else:
                if ph == "wipe":
                    goal = to_world(es["wp"][i][es["k"][i]])
                else:
                    left = info["inked"][i] & ~info["erased"][i]
                    if not left.any():
                        self._set(es, i, "lift")
                        return a
                    loc = rot.T @ (eraser_w - bpos[:2] - es["est_noise"][i])
                    cells = es["cells"][left]
                    goal = to_world(cells[np.argmin(((cells - loc) ** 2).sum(-1))])
                a[:2] = _step_toward(eraser_w, goal, 0.5, es["v"][i])
                if np.abs(eraser_w - goal).max() < 0.002:
                    if ph == "wipe":
                        es["k"][i] += 1
                        if es["k"][i] >= len(es["wp"][i]):
                            self._set(es, i, "touchup")
        elif ph == "lift":
            a[2] = 0.005
            if es["hold"][i] > 8:
                es["done"][i] = True
        return a


_EXPERTS = {"gear": GearExpert, "usb": UsbExpert, "box": BoxExpert, "wipe": WipeExpert}


def expert_tasks() -> tuple[str, ...]:
    """The tasks with a scripted expert."""
    return tuple(sorted(_EXPERTS))


def make_expert(task: str) -> Expert:
    """Scripted expert for ``task``; call ``init(env, state, seed)`` then ``expert(obs, es, env.privileged(state))``."""
    if task not in _EXPERTS:
        raise ValueError(f"no scripted expert for task={task!r}; available: {sorted(_EXPERTS)}")
    return _EXPERTS[task]()
