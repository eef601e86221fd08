"""A scripted LIBERO expert that plans from the simulator's privileged state.

The expert reads object poses (MuJoCo body/site positions, geom bounding boxes) and the BDDL goal
predicates (`env.parsed_problem["goal_state"]`) and turns each predicate into a chain of phases:
approach -> pre-grasp -> grasp -> lift -> transport -> place/insert -> release -> retreat (pick-and-place
for `On`/`In`), or approach -> grip handle -> pull/push -> release (`Open`/`Close`), or press (`TurnOn`).

Action convention (robosuite OSC_POSE with `use_delta=True`, LIBERO's default):
    action[0:3]  delta EEF position, world frame, in units of `POS_SCALE` metres (clipped to [-1, 1])
    action[3:6]  delta EEF rotation, world-frame axis-angle, in units of `ROT_SCALE` radians
    action[6]    gripper: -1 open, +1 close
All positions are metres in the MuJoCo world frame (table top at z ~ 0.90).

Each phase moves a setpoint along a minimum-jerk profile and the action is a proportional command
toward the *next* setpoint, so the motion is smooth (no jitter) and closed-loop: targets that depend on
a held object's pose are re-evaluated every step. Per-episode variation (speed, approach offset,
pauses, lift height) comes from a seeded `numpy.random.Generator`, so an episode is reproducible from
its seed.
"""

from __future__ import annotations

import numpy as np

from .motion import Phase, body_aabb, min_jerk, rot_error, rotz

POS_SCALE = 0.05  # metres per unit action: the OSC controller's output_max for position
ROT_SCALE = 0.5  # radians per unit action: the OSC controller's output_max for rotation
OPEN, CLOSE = -1.0, 1.0


class ScriptedExpert:
    """Closed-loop scripted policy for one LIBERO episode.

    Usage: `expert = ScriptedExpert(robosuite_env, seed)`; then each control step
    `action = expert.act()` (float32 (7,)), until `expert.done`. `expert.supported` is False when
    a goal predicate has no plan (the caller should skip the task).
    """

    def __init__(self, env, seed: int = 0, control_dt: float = 0.05):
        self.env = env
        self.sim = env.sim
        self.rng = np.random.default_rng(seed)
        self.dt = control_dt
        r = self.rng
        # Natural variation, fixed per episode: overall speed, approach offsets, pauses, lift height.
        self.speed = float(r.uniform(0.17, 0.26))
        self.lift = float(r.uniform(0.10, 0.15))
        self.approach_h = float(r.uniform(0.08, 0.12))  # hover height above a grasp before descending
        self.approach_xy = r.uniform(-0.012, 0.012, size=2)  # hover off to one side; pre-grasp corrects
        self.pause = lambda: int(r.integers(1, 5))
        self.jitter_xy = lambda s=0.004: r.uniform(-s, s, size=2)
        self.R0 = self._eef_mat().copy()  # keep the start (top-down) orientation, turning only about z
        self.yaw = 0.0
        self.R_tilt: np.ndarray | None = None  # full EEF orientation goal (drawer handles); None: top-down + yaw
        self.phases: list[Phase] = []
        self.unsupported: list[list[str]] = []
        self.goal = [list(map(str, g)) for g in env.parsed_problem["goal_state"]]
        # Open before placing into a drawer; close and switch on only once the objects are in place.
        order = {"open": 0, "on": 1, "in": 1, "close": 2, "turnon": 3, "turnoff": 3}
        plan = list(self.goal)
        for g in self.goal:  # "put X in the drawer" with the drawer shut: open it first
            if g[0].lower() == "in" and len(g) == 3 and ["open", g[2]] not in [[h[0].lower(), *h[1:]] for h in plan]:
                found = self._drawer_joint(g[2])
                if found is not None and self.sim.data.qpos[self.sim.model.jnt_qposadr[found[0]]] > -0.14:
                    plan.append(["open", g[2]])
        for pred in sorted(plan, key=lambda g: order.get(g[0].lower(), 1)):
            if not self._plan_predicate(pred):
                self.unsupported.append(pred)
        self.i = 0
        self.steps = 0
        self._last_eef: np.ndarray | None = None
        self.log: list[tuple[str, int]] = []

    # ------------------------------------------------------------------ state access
    def _eef_pos(self) -> np.ndarray:
        return self.sim.data.site_xpos[self.sim.model.site_name2id("gripper0_grip_site")].copy()

    def _eef_mat(self) -> np.ndarray:
        return self.sim.data.site_xmat[self.sim.model.site_name2id("gripper0_grip_site")].reshape(3, 3)

    def _pos(self, name: str) -> np.ndarray:
        """Body position of an object/fixture, or site position of a region (metres, (3,))."""
        if name in self.env.obj_body_id:
            return self.sim.data.body_xpos[self.env.obj_body_id[name]].copy()
        return self.sim.data.get_site_xpos(name).copy()

    def _aabb(self, name: str):
        return body_aabb(self.sim, int(self.env.obj_body_id[name]))

    def _finger_axis(self) -> np.ndarray:
        """Unit world vector (3,) along which the fingers close, from the two finger bodies."""
        m, d = self.sim.model, self.sim.data
        a = d.body_xpos[m.body_name2id("gripper0_leftfinger")]
        b = d.body_xpos[m.body_name2id("gripper0_rightfinger")]
        v = (a - b)[:3]
        v[2] = 0.0
        return v / (np.linalg.norm(v) + 1e-9)

    @property
    def supported(self) -> bool:
        return not self.unsupported

    @property
    def done(self) -> bool:
        return self.i >= len(self.phases)

    # ------------------------------------------------------------------ planning
    def _plan_predicate(self, pred: list[str]) -> bool:
        kind = pred[0].lower()
        if kind in ("on", "in") and len(pred) == 3:
            self._plan_pick_place(pred[1], pred[2], inside=(kind == "in"))
            return True
        if kind in ("open", "close") and len(pred) == 2:
            return self._plan_drawer(pred[1], opening=(kind == "open"))
        if kind == "turnon" and len(pred) == 2:
            return self._plan_knob(pred[1])
        return False

    # ------------------------------------------------------------------ articulated objects
    def _joint_of(self, name: str):
        """(joint id, its body id) of a region's or object's first articulation joint, or None."""
        m = self.sim.model
        holder = self.env.object_sites_dict.get(name) or self.env.get_object(name)
        joints = [j for j in getattr(holder, "joints", []) if m.jnt_type[m.joint_name2id(j)] != 0]
        if not joints:
            return None
        jid = m.joint_name2id(joints[0])
        return jid, int(m.jnt_bodyid[jid])

    def _drawer_joint(self, name: str):
        """(slide joint id, drawer body id) when `name` is a region of a slide drawer, else None."""
        if name not in getattr(self.env, "object_sites_dict", {}):
            return None
        try:
            found = self._joint_of(name)
        except Exception:
            return None
        if found is None or self.sim.model.jnt_type[found[0]] != 2:
            return None
        return found

    def _body_geoms(self, bid: int) -> list[int]:
        m = self.sim.model
        return [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and (m.geom_contype[g] or m.geom_conaffinity[g])]

    def _yaw_to_align(self, direction: np.ndarray) -> float:
        """EEF yaw (radians, |yaw| <= pi/2) that puts the finger-closing axis along `direction` (xy)."""
        f = self._finger_axis()
        d = np.arctan2(direction[1], direction[0]) - np.arctan2(f[1], f[0])
        return float((d + np.pi / 2) % np.pi - np.pi / 2)

    def _plan_drawer(self, region: str, opening: bool) -> bool:
        """Slide drawers (cabinets): grasp the handle and pull it out, or push its front back in.

        A cabinet's slide joint opens toward negative qpos, so the pull direction is -axis. The handle
        is the drawer body's collision geom lying furthest along the pull direction.
        """
        found = self._joint_of(region)
        if found is None or self.sim.model.jnt_type[found[0]] != 2:  # 2 = slide
            return False
        jid, bid = found
        m, d, sp, st = self.sim.model, self.sim.data, self.speed, {}
        qadr = m.jnt_qposadr[jid]

        def pull_dir():
            v = -d.xaxis[jid].copy()
            v[2] = 0.0
            return v / (np.linalg.norm(v) + 1e-9)

        def handle():
            g = max(self._body_geoms(bid), key=lambda g: float(d.geom_xpos[g] @ pull_dir()))
            return d.geom_xpos[g].copy()

        def init():
            st["h0"], st["q0"] = handle(), float(d.qpos[qadr])
            self.yaw = self._yaw_to_align(pull_dir()) if opening else self._yaw_to_align(np.cross([0, 0, 1.0], pull_dir()))

        def at(offset_along_pull: float, dz: float = 0.0):
            return lambda: st["h0"] + pull_dir() * offset_along_pull + np.array([0.0, 0.0, dz])

        def horizontal():
            # Hand level, pointing into the cabinet (-pull), fingers closing vertically: they pass above
            # and below the handle bar, whose 1.6 cm gap to the drawer front admits no top-down finger.
            R0 = self.R0
            a0 = R0[:, int(np.argmin(R0[2]))]  # the approach axis (points down at the start)
            f0 = self._finger_axis()
            f0 = f0 - (f0 @ a0) * a0
            f0 /= np.linalg.norm(f0)
            best = None
            for fz in (1.0, -1.0):
                A = np.stack([-pull_dir(), np.array([0.0, 0.0, fz]), np.cross(-pull_dir(), [0.0, 0.0, fz])], 1)
                B = np.stack([a0, f0, np.cross(a0, f0)], 1)
                R = A @ B.T @ R0
                ang = float(np.linalg.norm(rot_error(R, R0)))
                if best is None or ang < best[0]:
                    best = (ang, R)
            st["h0"], st["q0"] = handle(), float(d.qpos[qadr])
            self.R_tilt = best[1]

        def upright():
            self.R_tilt = None
            self.yaw = 0.0

        if opening:
            stroke = 0.17  # the joint range is [-0.16, 0.01]; 'open' means qpos < -0.14
            self.phases += [
                Phase("approach", at(0.14, 0.06), OPEN, sp * 1.2, on_start=horizontal, timeout=30),
                Phase("align", at(0.10, 0.0), OPEN, sp * 0.6, tol=0.006),
                Phase("insert", at(0.03, 0.0), OPEN, sp * 0.6, tol=0.006, timeout=15),
                Phase("engage", at(-0.004, 0.0), OPEN, sp * 0.3, tol=0.005, timeout=15),
                Phase("grasp", None, CLOSE, steps=9),
                Phase("pull", at(stroke), CLOSE, sp * 0.6, tol=0.01, timeout=25),
                Phase("release", None, OPEN, steps=5),
                Phase("back-off", at(stroke + 0.05), OPEN, sp),
                Phase("upright", lambda: st["h0"] + pull_dir() * (stroke + 0.06) + np.array([0, 0, 0.08]), OPEN, sp,
                      on_start=upright, timeout=20),
            ]
        else:
            # Push the handle home with closed fingers: at qpos = 0 it sits at h0 + pull * q0 (q0 < 0),
            # and the fingertips touch it ~1.5 cm in front of its centre; aim a little past home.
            home = lambda: st["h0"] + pull_dir() * (st["q0"] + 0.015 - 0.012)
            self.phases += [
                Phase("approach", at(0.06, 0.10), CLOSE, sp * 1.2, on_start=init),
                Phase("lower", at(0.06, 0.0), CLOSE, sp * 0.6),
                Phase("push", home, CLOSE, sp * 0.4, tol=0.01, timeout=30),
                Phase("retreat", lambda: home() + pull_dir() * 0.05 + np.array([0, 0, 0.10]), CLOSE, sp),
            ]
        return True

    def _plan_knob(self, name: str) -> bool:
        """Stove knobs (hinge about z): push the knob's lever tip tangentially to turn it ~1 rad."""
        found = self._joint_of(name)
        if found is None or self.sim.model.jnt_type[found[0]] != 3:  # 3 = hinge
            return False
        jid, bid = found
        d, sp, st = self.sim.data, self.speed, {}

        def init():
            centre = d.xanchor[jid].copy()
            tip = max((d.geom_xpos[g].copy() for g in self._body_geoms(bid)),
                      key=lambda p: np.linalg.norm((p - centre)[:2]))
            r = tip - centre
            r[2] = 0.0
            tangent = np.cross(d.xaxis[jid], r)  # positive rotation moves the tip this way
            tangent[2] = 0.0
            tangent /= np.linalg.norm(tangent) + 1e-9
            st.update(tip=tip, t=tangent)
            self.yaw = self._yaw_to_align(np.cross([0, 0, 1.0], tangent))

        def at(along: float, dz: float):
            return lambda: st["tip"] + st["t"] * along + np.array([0.0, 0.0, dz])

        self.phases += [
            Phase("approach", at(-0.035, 0.10), CLOSE, sp * 1.2, on_start=init),
            Phase("lower", at(-0.035, 0.005), CLOSE, sp * 0.5, tol=0.006),
            Phase("push", at(0.05, 0.005), CLOSE, sp * 0.3, tol=0.01, timeout=25),
            Phase("retreat", at(0.05, 0.12), CLOSE, sp),
        ]
        return True

    def _grasp_spec(self, obj: str) -> tuple[np.ndarray, float]:
        """Grasp point offset from the object's body origin (3,) and EEF yaw (radians).

        Bowls are taken by the rim (a centre grasp closes on nothing); other objects at their
        bounding-box centre, a little below the top, fingers across the short horizontal side.
        """
        lo, hi = self._aabb(obj)
        origin = self._pos(obj)
        size = hi - lo
        centre = (lo + hi) / 2.0
        if "bowl" in obj or "plate" in obj:
            # Rim grasp: the grip site over the wall, one finger inside, the other ~4 cm outside. Of the
            # four rim points (two sides x two yaws) take the one whose outer finger is clearest of
            # neighbouring objects (a ramekin or a box next to the bowl blocks the descent).
            radius = 0.5 * min(size[0], size[1])
            r_off = max(0.03, radius - 0.018)
            z_off = min(0.02, hi[2] - origin[2] - 0.01)
            def pick(clear):
                best = None
                for yaw in (0.0, np.pi / 2, -np.pi / 2):
                    axis = rotz(yaw) @ self._finger_axis()
                    for sign in (1.0, -1.0):
                        rim = centre[:2] + sign * axis[:2] * r_off
                        outer = centre[:2] + sign * axis[:2] * (r_off + 0.045)
                        clearance = min(clear(outer, obj, hi[2]), clear(rim, obj, hi[2]) + 0.02)
                        score = clearance - 0.01 * abs(yaw)  # prefer not to turn, all else equal
                        if best is None or score > best[0]:
                            best = (score, rim, yaw)
                return best

            best = pick(self._clearance)
            off = np.array([best[1][0] - origin[0], best[1][1] - origin[1], z_off])
            return off, best[2]
        off = centre - origin
        off[2] = (hi[2] - origin[2]) - min(0.035, 0.5 * size[2])
        yaw = 0.0
        axis = self._finger_axis()
        # Fingers should close across the narrower side; rotate 90 degrees about z if needed.
        along_x = abs(axis[0]) > abs(axis[1])
        narrow_x = size[0] < size[1]
        if along_x != narrow_x and max(size[0], size[1]) > 0.075:
            yaw = np.pi / 2
        return off, yaw

    def _container_top(self, obj: str) -> float | None:
        """Top z (m) of another body around `obj` (its box holds obj's xy) whose walls rise 3 cm above
        obj's bottom, i.e. a drawer or basket the object sits in; None when it stands free."""
        own = self._pos(obj)
        lo_o, _ = self._aabb(obj)
        top = None
        for name, bid in self.env.obj_body_id.items():
            if name == obj:
                continue
            lo, hi = body_aabb(self.sim, int(bid))
            if np.all(lo[:2] <= own[:2]) and np.all(own[:2] <= hi[:2]) and hi[2] > lo_o[2] + 0.03 \
                    and (hi - lo)[:2].max() <= 0.6:
                top = hi[2] if top is None else max(top, hi[2])
        return top

    def _clearance(self, xy: np.ndarray, exclude: str, z_top: float) -> float:
        """Horizontal distance (m) from xy (2,) to the nearest other object reaching above z_top - 4 cm."""
        best = 1.0
        own_xy = self._pos(exclude)[:2]
        for name, bid in self.env.obj_body_id.items():
            if name == exclude:
                continue
            lo, hi = body_aabb(self.sim, int(bid))
            if hi[2] < z_top - 0.04 or (hi - lo)[:2].max() > 0.6:  # flat, or a whole counter/table
                continue
            if np.all(lo[:2] <= own_xy) and np.all(own_xy <= hi[:2]):
                # The object sits inside this body's box (a drawer, a basket): its box says nothing,
                # so measure to each of its walls (collision geoms as oriented boxes) instead.
                best = min(best, self._geom_clearance(int(bid), xy, z_top))
                continue
            gap = np.maximum(np.maximum(lo[:2] - xy, xy - hi[:2]), 0.0)
            best = min(best, float(np.linalg.norm(gap)))
        return best

    def _geom_clearance(self, bid: int, xy: np.ndarray, z_top: float) -> float:
        """Horizontal distance (m) from xy (2,) to the nearest collision geom of body `bid`'s subtree
        that reaches above z_top - 4 cm, each geom taken as its oriented bounding box."""
        m, d = self.sim.model, self.sim.data
        best = 1.0
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            while b != bid and b != 0:
                b = m.body_parentid[b]
            if b != bid or (m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0):
                continue
            c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            R = d.geom_xmat[g].reshape(3, 3)
            centre = d.geom_xpos[g] + R @ c
            if centre[2] + (np.abs(R) @ h)[2] < z_top - 0.04 or (np.abs(R) @ h)[:2].max() > 0.3:
                continue  # low (a floor, a base) or a whole table-sized slab
            q = R.T @ np.array([xy[0] - centre[0], xy[1] - centre[1], 0.0])
            best = min(best, float(np.linalg.norm(np.maximum(np.abs(q) - h, 0.0))))
        return best

    def _plan_pick_place(self, obj: str, dst: str, inside: bool) -> None:
        sp = self.speed
        st: dict = {}

        def grasp_point():
            return self._pos(obj) + st["off"]

        def above(p, h):
            q = p.copy()
            q[2] += h
            return q

        def init():
            off, yaw = self._grasp_spec(obj)
            off[:2] += self.jitter_xy(0.003)
            st["off"] = off
            self.yaw = yaw
            lo, hi = self._aabb(obj)
            st["obj_bottom"] = self._pos(obj)[2] - lo[2]  # origin height above the object's lowest point
            # Inside a container (an open drawer): lift the bottom 6 cm over its walls, then carry the
            # object out level before descending, so it does not clip the walls or the handle.
            walls = self._container_top(obj)
            st["lift"] = self.lift if walls is None else max(self.lift, walls - lo[2] + 0.06)
            st["boxed"] = walls is not None

        def dst_top():
            if dst in self.env.obj_body_id:
                lo, hi = self._aabb(dst)
                p = self._pos(dst)
                p[2] = hi[2] if not inside else lo[2] + 0.5 * (hi[2] - lo[2])
                return p
            p = self._pos(dst)
            drawer = self._drawer_joint(dst) if inside else None
            if drawer is not None:  # a drawer's region site sits at its rim: aim at its floor instead
                p[2] = body_aabb(self.sim, drawer[1])[0][2] + 0.01
            return p

        def held_offset():
            # EEF minus object origin, measured once the object is lifted: keeps the placement exact.
            st["held"] = self._eef_pos() - self._pos(obj)

        def place_target(h):
            t = dst_top()
            q = t + st["held"]
            q[2] = t[2] + st["obj_bottom"] + st["held"][2] + h
            return q

        def carry_target():
            q = place_target(0.08)
            q[2] = max(q[2], st["gp"][2] + st["lift"])
            return q

        def carry_phases():  # only for an object taken out of a container
            if not st.get("boxed"):
                return
            k = self.phases.index(transport)
            self.phases.insert(k, Phase("carry", carry_target, CLOSE, sp * 0.8, tol=0.02))

        transport = Phase("transport", lambda: place_target(0.08), CLOSE, sp, tol=0.012)
        self.phases += [
            Phase("approach", lambda: above(grasp_point(), self.approach_h) + np.r_[self.approach_xy, 0.0], OPEN,
                  sp * 1.2, on_start=init),
            Phase("pre-grasp", lambda: above(grasp_point(), 0.04), OPEN, sp * 0.6),
            Phase("descend", grasp_point, OPEN, sp * 0.4, tol=0.006),
            Phase("grasp", None, CLOSE, steps=12, on_start=lambda: st.__setitem__("gp", grasp_point())),
            Phase("lift", lambda: above(st["gp"], st["lift"]), CLOSE, sp * 0.7),
            Phase("settle", None, CLOSE, steps=2, on_start=lambda: (held_offset(), carry_phases())),
            transport,
            Phase("place", lambda: place_target(0.015 if not inside else 0.03), CLOSE, sp * 0.4, tol=0.008),
            Phase("release", None, OPEN, steps=8, on_start=lambda: st.__setitem__("rel", self._eef_pos())),
            Phase("retreat", lambda: above(st["rel"], 0.08), OPEN, sp * 0.8),
        ]

    # ------------------------------------------------------------------ control
    def act(self) -> np.ndarray:
        """The next action, float32 (7,). After the last phase: hold still, gripper open."""
        eef = self._eef_pos()
        if self.done:
            return self._command(eef, eef, OPEN)
        ph = self.phases[self.i]
        if ph._start is None:
            if ph.on_start is not None:
                ph.on_start()
            ph._start = eef.copy()
            if ph.steps:
                ph._T = ph.steps + (self.pause() if ph.name in ("grasp", "release") else 0)
            else:
                dist = np.linalg.norm(ph.target() - eef)
                ph._T = max(4, int(np.ceil(dist / max(ph.speed, 1e-3) / self.dt)))
        ph._t += 1
        if ph.target is None:
            sp = ph._start
            finished = ph._t >= ph._T
        else:
            goal = ph.target()
            s = min_jerk(ph._t / ph._T)
            sp = ph._start + s * (goal - ph._start)
            close = np.linalg.norm(goal - eef) < ph.tol
            # A move blocked by contact (fingertips on a rim, a held load sagging) stops making
            # progress; once past its nominal duration, waiting longer only adds idle frames.
            moved = np.linalg.norm(eef - self._last_eef) if self._last_eef is not None else 1.0
            ph._stall = ph._stall + 1 if moved < 0.0015 else 0
            finished = ph._t >= ph._T and (close or ph._stall >= 3 or ph._t >= ph._T + ph.timeout)
        self._last_eef = eef
        a = self._command(sp, eef, ph.gripper)
        if finished:
            err = 0.0 if ph.target is None else float(np.linalg.norm(ph.target() - eef))
            self.log.append((ph.name, ph._t, round(err, 4)))  # (phase, steps it took): for diagnostics
            self.i += 1
        self.steps += 1
        return a

    def _command(self, setpoint: np.ndarray, eef: np.ndarray, grip: float) -> np.ndarray:
        a = np.zeros(7)
        a[:3] = np.clip((setpoint - eef) / POS_SCALE * 1.5, -1.0, 1.0)
        R_goal = self.R_tilt if self.R_tilt is not None else rotz(self.yaw) @ self.R0
        a[3:6] = np.clip(rot_error(R_goal, self._eef_mat()) / ROT_SCALE * 1.0, -0.5, 0.5)
        a[6] = grip
        return a.astype(np.float32)
