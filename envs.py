"""Environments whose dynamics drift gradually, with no task boundaries (paper Section 5, Appendices E-F).

Two families, both driven by a drift process indexed by the global environment step t of the whole run:

- DeepMind Control bodies (`cheetah`, `walker`, `quadruped`, `humanoid`, or any suite `domain-task`) whose mass
  and inertia are scaled by s in [1 - a, 1 + a], a new s every 10 episodes (Section 5.3, Appendices E.2 and F.2).
  Actions in [-1, 1] are mapped linearly onto each body's dm_control `action_spec()` range (quadruped's
  actuators are not [-1, 1]);
- slippery 3D four rooms (`fourrooms`, Miniworld; Appendices E.1 and F.1): every step the chosen action is
  replaced, with a drifting probability p_t, by a uniformly random different action; two tasks with reversed
  rewards. "move back" is the authors' action: turn 180 degrees, then one forward step.

Drift processes (`make_drift`, Appendix E): `periodic` noisy sine, `nonperiodic` noisy sine with redrawn
half-periods, `ou` (Ornstein-Uhlenbeck on the normalised value) and `none` (constant nominal value), at severities
mild / moderate / severe = 25 / 50 / 100 % of the maximum amplitude (Section 5.3, Appendix T). The parameters
the paper does not state are chosen and explained in docs/envs.md.

Evaluation under the training conditions: build a second env with `make_env` and call
`match_drift(eval_env, train_env)` before each evaluation. It freezes the eval env at the training env's
current drift value (and task) without advancing the training env's drift clock or changing its draws.

Checkpoints: `env.unwrapped.state_dict()` and `load_state_dict(state)` on an env built with the same arguments
continue exactly as the original would have (drift process, clocks, held values and every RNG, the action
space's included), mid-episode too: the state holds the running episode (a body's MuJoCo state, the
four-rooms agent's pose, the episode's step count), and the loaded env continues it with `step()`.

Importing this file changes nothing: the headless rendering defaults (MUJOCO_GL=egl, PYGLET_HEADLESS=true) are
set only right before dm_control or Miniworld is first imported. It imports nothing from the project, so it can
be copied next to one algorithm script.
"""

import contextlib
import copy
import dataclasses
import difflib
import io
import logging
import math
import os
import sys
import warnings
from pathlib import Path
from typing import Optional

import gymnasium as gym
import numpy as np

SEVERITIES = {"mild": 0.25, "moderate": 0.5, "severe": 1.0}
DRIFTS = ("periodic", "nonperiodic", "ou", "none")
BODIES = {"cheetah": "cheetah-run", "walker": "walker-run", "quadruped": "quadruped-run", "humanoid": "humanoid-walk"}
FOURROOMS = "fourrooms"

# Drift parameters of each family (Appendix E; docs/envs.md); every one can be overridden through make_env.
MASS_DRIFT = {
    "periodic": dict(period=250_000, phase=0.0, noise_std=0.05),
    "nonperiodic": dict(period=250_000, noise_std=0.05),
    "ou": dict(theta=1e-5, sigma=1e-3, mu=0.5),  # mu = 0.5 of the range = nominal mass 1.0
    "none": dict(),
}
SLIP_DRIFT = {
    "periodic": dict(period=2_000_000, phase=-math.pi / 2, noise_std=0.05),  # starts at p = 0
    "nonperiodic": dict(period=500_000, noise_std=0.05),
    "ou": dict(theta=1e-5, sigma=1e-3, mu=1 / 3),  # mu = 1/3 of [0, 0.45] = 0.15
    "none": dict(),
}
DRIFT_OVERRIDES = {"period": "period", "phase": "phase", "noise_std": "noise_std",
                   "ou_theta": "theta", "ou_sigma": "sigma", "ou_mu": "mu"}  # make_env name -> make_drift name


GL_HINT = ("{what} could not load its OpenGL library ({error!r}). Headless rendering uses EGL (MUJOCO_GL={gl}, "
           "PYGLET_HEADLESS={pyglet}); on Debian/Ubuntu install it with `apt-get install libegl1 libgl1-mesa-dri`, "
           "or set MUJOCO_GL / PYGLET_HEADLESS yourself to a backend this machine has.")


def _gl_error(what, error):
    return RuntimeError(GL_HINT.format(what=what, error=error, gl=os.environ.get("MUJOCO_GL"),
                                       pyglet=os.environ.get("PYGLET_HEADLESS")))


def headless_default(name, value):
    """Set the rendering backend variable `name` to `value` unless the user set it or a real display exists.
    Called right before dm_control (MUJOCO_GL) or Miniworld (PYGLET_HEADLESS) is first imported, which read it."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    os.environ.setdefault(name, value)
    if name == "PYGLET_HEADLESS" and "pyglet" in sys.modules:  # pyglet read the variable at its import: set it
        sys.modules["pyglet"].options["headless"] = os.environ[name].lower() in ("1", "true")


class _DropMessages(logging.Filter):
    """Drops the log records that contain `text`."""

    def __init__(self, text):
        super().__init__()
        self.text = text

    def filter(self, record):
        return self.text not in record.getMessage()


@contextlib.contextmanager
def _quiet_settotalmass():
    """MuJoCo warns through absl that cheetah.xml's `settotalmass` is deprecated, at every model load; it is
    dm_control's file and harmless here (we scale the compiled masses ourselves), so drop it during our loads."""
    logger, drop = logging.getLogger("absl"), _DropMessages("settotalmass")
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


def _suite():
    """dm_control's suite; a missing EGL library becomes an error that says what to install."""
    headless_default("MUJOCO_GL", "egl")
    try:
        from dm_control import suite
    except (ImportError, AttributeError, RuntimeError) as error:  # PyOpenGL fails with AttributeError
        raise _gl_error("dm_control", error) from error
    return suite


def _rng_state(rng):
    """A numpy Generator's state as a plain dict (picklable); `rng.bit_generator.state = it` restores it."""
    return rng.bit_generator.state


def _choice(name, value, valid):
    if value not in valid:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(map(str, valid))}")


# ----------------------------------------------------------------------------------------------------------
# Drift processes: value(t) in [low, high], t = global env step, queried with non-decreasing t.
# ----------------------------------------------------------------------------------------------------------
class _Noise:
    """N(0, 1) draws as a pure function of (seed, stream, t): chunks of a seeded generator, one chunk cached,
    so a value never depends on how often, or how sparsely, the process was queried."""

    CHUNK = 4096

    def __init__(self, seed, stream):
        self.key, self.chunk, self.table = (int(seed), stream), None, None

    def __call__(self, t):
        chunk, i = divmod(int(t), self.CHUNK)
        if chunk != self.chunk:
            self.chunk, self.table = chunk, np.random.default_rng([*self.key, chunk]).standard_normal(self.CHUNK)
        return float(self.table[i])


class Drift:
    """Maps a normalised process u(t) in [0, 1] to [low, high]."""

    def __init__(self, low, high, seed):
        if not (math.isfinite(low) and math.isfinite(high) and low <= high):
            raise ValueError(f"drift range needs finite low <= high, got [{low}, {high}]")
        self.low, self.high, self.seed = float(low), float(high), int(seed)
        self.t = 0  # last queried step

    def value(self, t):
        if t < self.t:
            raise ValueError(f"drift queried at t={t} after t={self.t}; query with non-decreasing t")
        self.t = t
        return self.low + (self.high - self.low) * self.u(t)

    def u(self, t):
        raise NotImplementedError


class PeriodicDrift(Drift):
    """u(t) = clip(0.5 (sin(2 pi t / P + phase) + 1) + eps_t, 0, 1), eps_t ~ N(0, noise_std^2)."""

    def __init__(self, low, high, seed, period, phase=0.0, noise_std=0.05):
        super().__init__(low, high, seed)
        if period <= 0 or noise_std < 0:
            raise ValueError(f"periodic drift needs period > 0 and noise_std >= 0, got {period}, {noise_std}")
        self.period, self.phase, self.noise_std, self.noise = period, phase, noise_std, _Noise(seed, 0)

    def u(self, t):
        clean = 0.5 * (math.sin(2 * math.pi * t / self.period + self.phase) + 1)
        return min(1.0, max(0.0, clean + self.noise_std * self.noise(t)))


class NonPeriodicDrift(Drift):
    """A sine whose half-period H = max(1, (P/2)(1 + 0.8 z)) is redrawn at every half-cycle; the phase advances
    pi/H per step and the overshoot carries into the next half-cycle. u = clip(0.5 (sin + 1) + eps, 0, 1)."""

    def __init__(self, low, high, seed, period, noise_std=0.05):
        super().__init__(low, high, seed)
        if period <= 0 or noise_std < 0:
            raise ValueError(f"nonperiodic drift needs period > 0 and noise_std >= 0, got {period}, {noise_std}")
        self.period, self.noise_std, self.noise, self.draw_half = period, noise_std, _Noise(seed, 0), _Noise(seed, 1)
        # current half-cycle: index i, start step, phase carried in at its start, half-period
        self.i, self.start, self.carry = 0, 0, 0.0
        self.half = self._half_period(0)
        self.half_periods = [self.half]  # every H drawn so far, for tests and plots

    def _half_period(self, i):
        return max(1.0, 0.5 * self.period * (1 + 0.8 * self.draw_half(i)))

    def _steps_in_half(self):
        # smallest j >= 1 with carry + j * pi / H >= pi, computed by the same formula whatever the query pattern
        dphi = math.pi / self.half
        j = max(1, math.ceil((math.pi - self.carry) / dphi))
        while j > 1 and self.carry + (j - 1) * dphi >= math.pi:
            j -= 1
        while self.carry + j * dphi < math.pi:
            j += 1
        return j

    def u(self, t):
        while t >= self.start + (j := self._steps_in_half()):  # advance whole half-cycles, O(1) each
            self.carry = self.carry + j * math.pi / self.half - math.pi
            self.i, self.start = self.i + 1, self.start + j
            self.half = self._half_period(self.i)
            self.half_periods.append(self.half)
        phase = self.carry + (t - self.start) * math.pi / self.half
        clean = 0.5 * ((-1) ** self.i * math.sin(phase) + 1)  # sin(i pi + phase)
        return min(1.0, max(0.0, clean + self.noise_std * self.noise(t)))


class OUDrift(Drift):
    """Ornstein-Uhlenbeck on the normalised value, one tick per env step:
    u <- clip(u + theta (mu - u) + sigma z, 0, 1), z ~ N(0, 1), u_0 = mu (or u0)."""

    def __init__(self, low, high, seed, theta=1e-5, sigma=1e-3, mu=0.5, u0=None):
        super().__init__(low, high, seed)
        u0 = mu if u0 is None else u0
        if not (0 < theta <= 1 and sigma >= 0 and 0 <= mu <= 1 and 0 <= u0 <= 1):
            raise ValueError(f"ou drift needs 0 < theta <= 1, sigma >= 0, mu and u0 in [0, 1]; "
                             f"got {theta}, {sigma}, {mu}, {u0}")
        self.theta, self.sigma, self.mu, self.noise = theta, sigma, mu, _Noise(seed, 0)
        self.state, self.state_t = u0, 0

    def u(self, t):
        x, theta, sigma, mu, noise = self.state, self.theta, self.sigma, self.mu, self.noise
        for s in range(self.state_t, t):  # step by step from the last query: same path for any query pattern
            x = min(1.0, max(0.0, x + theta * (mu - x) + sigma * noise(s)))
        self.state, self.state_t = x, t
        return x


class ConstantDrift(Drift):
    """`none`: a stationary control run at the nominal value."""

    def __init__(self, low, high, seed, value=None):
        super().__init__(low, high, seed)
        self.constant = 0.5 * (low + high) if value is None else float(value)
        if not low <= self.constant <= high:
            raise ValueError(f"constant drift value {self.constant} outside [{low}, {high}]")

    def value(self, t):
        return self.constant


_DRIFT_CLASSES = {"periodic": PeriodicDrift, "nonperiodic": NonPeriodicDrift, "ou": OUDrift, "none": ConstantDrift}


def make_drift(kind, low, high, seed, **params):
    """A drift process over [low, high]: `periodic` (period, phase, noise_std), `nonperiodic` (period, noise_std),
    `ou` (theta, sigma, mu, u0: all on the normalised [0, 1] value) or `none` (value, default the midpoint)."""
    _choice("drift", kind, DRIFTS)
    return _DRIFT_CLASSES[kind](low, high, seed, **params)


def _drift_params(defaults, kind, overrides):
    """The family's defaults for this kind, updated by the make_env overrides this kind uses."""
    params = dict(defaults[kind])
    for name, key in DRIFT_OVERRIDES.items():
        if name in overrides and key in params:
            params[key] = overrides[name]
    return params


# ----------------------------------------------------------------------------------------------------------
# DeepMind Control bodies with drifting mass (Section 5.3, Appendices E.2, F.2)
# ----------------------------------------------------------------------------------------------------------
_PhysicsError = None  # dm_control's, bound on first use (importing dm_control is slow)


class DriftingBody(gym.Env):
    """A dm_control suite task as a gymnasium env (flat float32 observations, 1000-step episodes ending in
    truncation) whose *nominal* body masses and inertias (every body but the world) are scaled by
    s = drift.value(global step), refreshed at every `episodes_per_change`-th reset. Actions in [-1, 1] are
    mapped linearly onto the task's `action_spec()` [minimum, maximum], so -1 / +1 reach each actuator's limits.

    `reset(seed=s)` re-seeds the task's initial states and restarts the drift clock with seed s; a plain
    `reset()` keeps the clock running across episodes. A dm_control PhysicsError ends the episode as
    truncated (reward 0, the last valid observation as next observation), with a warning and
    `physics_errors += 1`, instead of killing the run. The physics is `env.unwrapped.physics`.

    We talk to dm_control directly rather than through shimmy's adapter: its per-step observation copies
    cost 10-20 % of a cheetah step (benchmarks/env_overhead.py), more than the whole budget for a wrapper."""

    metadata = {"render_modes": []}

    def __init__(self, domain, task, drift_kind, low, high, seed=0, drift_params=None, episodes_per_change=10):
        global _PhysicsError
        suite = _suite()
        from dm_control.rl.control import PhysicsError as _PhysicsError

        if episodes_per_change < 1:
            raise ValueError(f"episodes_per_change must be >= 1, got {episodes_per_change}")
        self.domain, self.task_name = domain, task
        with _quiet_settotalmass():
            self.dm_env = suite.load(domain, task, task_kwargs={"random": seed})
        self.drift_kind, self.low, self.high = drift_kind, low, high
        self.drift_params, self.episodes_per_change = dict(drift_params or {}), episodes_per_change
        model = self.physics.model
        self.nominal_mass, self.nominal_inertia = model.body_mass.copy(), model.body_inertia.copy()
        specs = self.dm_env.observation_spec().values()
        self._all_1d = all(len(spec.shape) == 1 for spec in specs)  # then one concatenate flattens it all
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (sum(int(np.prod(s.shape)) for s in specs),),
                                                np.float32)
        spec = self.dm_env.action_spec()
        self.action_space = gym.spaces.Box(-1.0, 1.0, spec.shape, np.float32)
        low, high = np.broadcast_to(spec.minimum, spec.shape), np.broadcast_to(spec.maximum, spec.shape)
        self._action_scale, self._action_offset = (high - low) / 2, (high + low) / 2  # a -> offset + scale a
        if (low == -1).all() and (high == 1).all():
            self._action_scale = None  # already [-1, 1]: skip the map (cheetah, walker, humanoid)
        self.physics_errors, self.held, self.scale = 0, None, None
        self._restart_clock(seed)

    @property
    def physics(self):
        return self.dm_env.physics

    def _restart_clock(self, seed):
        self.drift = make_drift(self.drift_kind, self.low, self.high, seed, **self.drift_params)
        self.global_step, self.episode = 0, 0

    def set_scale(self, scale):
        """Scale mass and inertia from their nominal values (so a scale never compounds), then refresh the
        derived constants (subtree masses, inverse weights, ...) with mj_setConst."""
        import mujoco

        model = self.physics.model
        model.body_mass[1:] = self.nominal_mass[1:] * scale  # body 0 is the world
        model.body_inertia[1:] = self.nominal_inertia[1:] * scale
        mujoco.mj_setConst(model.ptr, self.physics.data.ptr)
        self.scale = float(scale)

    def _flat(self, observation):
        parts = tuple(observation.values()) if self._all_1d else [np.ravel(v) for v in observation.values()]
        return np.concatenate(parts, dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self._restart_clock(seed)
            self.dm_env.task._random = np.random.RandomState(seed)  # the task draws initial states from it
        if self.held is not None:
            scale = self.held
        elif self.episode % self.episodes_per_change == 0:
            scale = self.drift.value(self.global_step)  # a new block of episodes starts here
        else:
            scale = self.scale
        if scale != self.scale:
            self.set_scale(scale)
        self.episode += 1
        self.last_obs = self._flat(self.dm_env.reset().observation)
        return self.last_obs, {"drift": self.scale}

    def step(self, action):
        self.global_step += self.held is None  # an evaluation env (held) has no drift clock
        if self._action_scale is not None:
            action = self._action_offset + self._action_scale * action
        try:
            timestep = self.dm_env.step(action)
        except _PhysicsError as error:
            self.physics_errors += 1
            warnings.warn(f"PhysicsError at mass scale {self.scale:.3f}, episode truncated: {error}")
            return self.last_obs, 0.0, False, True, {"drift": self.scale, "physics_error": True}
        self.last_obs = self._flat(timestep.observation)
        last = timestep.last()
        terminated = last and timestep.discount == 0  # suite tasks end by time limit: discount 1, truncation
        return self.last_obs, float(timestep.reward or 0.0), terminated, last and not terminated, {"drift": self.scale}

    def hold(self, drift, task=None):
        """Freeze this env at mass scale `drift` (applied at the next reset) and stop its drift clock."""
        if not self.low - 1e-9 <= drift <= self.high + 1e-9:
            raise ValueError(f"mass scale {drift} outside this env's range [{self.low}, {self.high}]")
        self.held = float(drift)

    def release(self):
        """Undo `hold`: the drift clock runs again from where it stopped."""
        self.held = None

    def drift_state(self):
        """The current drift value: the mass scale of the running block of episodes."""
        return {"drift": self.scale if self.held is None else self.held}

    def state_dict(self):
        """Everything later reset() / step() outcomes depend on, as plain python / numpy objects, at any point,
        mid-episode included: the loaded env continues with step() (or reset()) exactly as this one would."""
        import mujoco

        model, data, spec = self.physics.model.ptr, self.physics.data.ptr, mujoco.mjtState.mjSTATE_INTEGRATION
        physics = np.empty(mujoco.mj_stateSize(model, spec))  # qpos, qvel, act, time, warmstart, controls, ...
        mujoco.mj_getState(model, data, physics, spec)
        return {"env": f"{self.domain}-{self.task_name}", "drift": copy.deepcopy(self.drift),
                "global_step": self.global_step, "episode": self.episode, "scale": self.scale, "held": self.held,
                "physics_errors": self.physics_errors, "task_random": self.dm_env.task._random.get_state(),
                "np_random": _rng_state(self.np_random), "action_space": _rng_state(self.action_space.np_random),
                "physics": physics, "step_count": self.dm_env._step_count,  # the running episode's
                "reset_next_step": self.dm_env._reset_next_step, "last_obs": getattr(self, "last_obs", None)}

    def load_state_dict(self, state):
        """Restore a `state_dict()` of an env built with the same arguments; continue with step() or reset()."""
        import mujoco

        if state["env"] != f"{self.domain}-{self.task_name}":
            raise ValueError(f"state of {state['env']!r} cannot be loaded into {self.domain}-{self.task_name}")
        self.drift = copy.deepcopy(state["drift"])  # our copy mutates as it is queried
        self.global_step, self.episode, self.held = state["global_step"], state["episode"], state["held"]
        self.physics_errors = state["physics_errors"]
        self.set_scale(1.0 if state["scale"] is None else state["scale"])
        self.scale = state["scale"]
        self.dm_env.task._random = np.random.RandomState()
        self.dm_env.task._random.set_state(state["task_random"])
        self.np_random.bit_generator.state = state["np_random"]
        self.action_space.np_random.bit_generator.state = state["action_space"]
        model, data = self.physics.model.ptr, self.physics.data.ptr  # after set_scale: mj_setConst uses the data
        mujoco.mj_setState(model, data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(model, data)  # the derived quantities the next step starts from
        self.dm_env._step_count, self.dm_env._reset_next_step = state["step_count"], state["reset_next_step"]
        self.last_obs = state["last_obs"]

    def close(self):
        self.dm_env.close()


def _make_mass_env(env_id, drift, severity, seed, a_max=0.8, episodes_per_change=10, **drift_overrides):
    domain, task = BODIES.get(env_id, env_id).split("-", 1)
    if not 0 <= a_max < 1:
        raise ValueError(f"a_max must be in [0, 1): a mass scale 1 - a_max <= 0 is not a body, got {a_max}")
    a = SEVERITIES[severity] * a_max
    params = _drift_params(MASS_DRIFT, drift, drift_overrides)
    if drift == "none":
        params["value"] = 1.0
    return DriftingBody(domain, task, drift, 1 - a, 1 + a, seed, params, episodes_per_change)


# ----------------------------------------------------------------------------------------------------------
# Slippery 3D four rooms (Appendices E.1, F.1)
# ----------------------------------------------------------------------------------------------------------
def _fourrooms_class():
    """Defined on first use so that importing envs.py does not open an OpenGL context."""
    headless_default("PYGLET_HEADLESS", "true")
    try:
        from miniworld.entity import Box
        from miniworld.miniworld import MiniWorldEnv
        from miniworld.params import DEFAULT_PARAMS
        from pyglet.gl import GL_COMPILE, glCallList, glEndList, glGenLists, glNewList
    except ImportError as error:  # pyglet: 'Library "EGL" not found.'
        raise _gl_error("miniworld (pyglet)", error) from error

    class FixedBox(Box):
        """A box drawn from its own display list: Miniworld issues every GL call of a non-static entity from
        Python each frame (most of our per-step cost over raw FourRooms); this box records them once and
        replays them, the same image. Recorded again when its position, heading or colour changed. Not
        Miniworld's static list 1: every Miniworld env in a process shares that one and rewrites it at reset."""

        def __init__(self, color, lists):
            super().__init__(color=color)
            self.lists, self.recorded = lists, None  # lists: the env's display list id per colour, kept over resets

        def render(self):
            key = (self.pos.tobytes(), self.dir, self.color_vec.tobytes())
            if key != self.recorded:
                if self.color not in self.lists:
                    self.lists[self.color] = glGenLists(1)
                glNewList(self.lists[self.color], GL_COMPILE)
                super().render()
                glEndList()
                self.recorded = key
            glCallList(self.lists[self.color])

    class SlipperyFourRooms(MiniWorldEnv):
        """Four 6x6 rooms, a green and a yellow box; task 1 rewards green +1 / yellow -1, task 2 the reverse.
        Reaching a box terminates; 4000 steps truncate. Every step, with probability p_t = drift.value(t), the
        executed action is a uniformly random *different* one (`info["executed_action"]`); the agent keeps
        the action it chose. The env owns the task schedule: `tasks[k]` runs for global steps
        [k * steps_per_task, (k + 1) * steps_per_task); the episode running at a switch is truncated there,
        so a reward never flips inside an episode. `info["task"]` is the task of the running episode.
        "move back" (action 3) is the authors' action: turn 180 degrees, then one forward step (blocked by a
        wall: turned only), in one env step; Miniworld's own move_back steps backwards facing forward."""

        ACTION_NAMES = ("turn_left", "turn_right", "move_forward", "move_back")

        def __init__(self, drift_kind="periodic", low=0.0, high=0.45, seed=0, drift_params=None,
                     tasks=(1, 2, 1, 2), steps_per_task=5_000_000, max_episode_steps=4000, obs_size=84):
            if not 0 <= low <= high <= 1:
                raise ValueError(f"slip probabilities must lie in [0, 1], got [{low}, {high}]")
            if not tasks or any(task not in (1, 2) for task in tasks):
                raise ValueError(f"tasks must be a non-empty sequence of 1 and 2, got {tasks}")
            if steps_per_task < 1 or max_episode_steps < 1 or obs_size < 8:
                raise ValueError("steps_per_task and max_episode_steps must be >= 1 and obs_size >= 8")
            self.drift_kind, self.low, self.high, self.drift_params = drift_kind, low, high, dict(drift_params or {})
            self.tasks, self.steps_per_task = tuple(tasks), int(steps_per_task)
            self.held, self.held_task, self.box_lists = None, None, {}
            self._restart_clock(seed)
            self.task, self.slip_p = self.tasks[0], 0.0
            params = DEFAULT_PARAMS.no_random()
            params.set("forward_step", 0.27)
            params.set("turn_step", 90)
            printed = io.StringIO()
            with contextlib.redirect_stdout(printed):  # its frame buffers print "Falling back to num_samples=4"
                MiniWorldEnv.__init__(self, max_episode_steps=max_episode_steps, obs_width=obs_size,
                                      obs_height=obs_size, params=params, domain_rand=False)
            for line in printed.getvalue().splitlines():  # anything else it printed still reaches the user
                if not line.startswith("Falling back to num_samples="):
                    print(line)
            self.action_space = gym.spaces.Discrete(len(self.ACTION_NAMES))
            self.reset(seed=seed)  # MiniWorldEnv.__init__ reset with an unseeded generator: seed it

        def _restart_clock(self, seed):
            self.drift = make_drift(self.drift_kind, self.low, self.high, seed, **self.drift_params)
            self.slip_rng = np.random.default_rng([int(seed), 7])
            self.global_step = 0

        def scheduled_task(self):
            """The task of the schedule at the current global step (the last one after the schedule ends)."""
            return self.tasks[min(self.global_step // self.steps_per_task, len(self.tasks) - 1)]

        def _gen_world(self):
            rooms = [self.add_rect_room(min_x=x0, max_x=x0 + 6, min_z=z0, max_z=z0 + 6)
                     for x0, z0 in ((-7, 1), (1, 1), (1, -7), (-7, -7))]
            for a, b, door in ((0, 1, dict(min_z=3, max_z=5)), (1, 2, dict(min_x=3, max_x=5)),
                               (2, 3, dict(min_z=-5, max_z=-3)), (3, 0, dict(min_x=-5, max_x=-3))):
                self.connect_rooms(rooms[a], rooms[b], max_y=2.2, **door)  # 2-unit doorways
            green, yellow = FixedBox("green", self.box_lists), FixedBox("yellow", self.box_lists)
            self.green = self.place_entity(green, pos=np.array([1.5, 0.0, 1.5]), dir=0.0)
            self.yellow = self.place_entity(yellow, pos=np.array([-1.5, 0.0, -1.5]), dir=0.0)
            self.place_agent(dir=self.np_random.integers(4) * math.pi / 2)  # heading in {0, 90, 180, 270}

        def reset(self, *, seed=None, options=None):
            if seed is not None:
                self._restart_clock(seed)
            self.task = self.held_task if self.held_task is not None else self.scheduled_task()
            obs, info = super().reset(seed=seed, options=options)
            return obs, {**info, "drift": self.slip_p, "task": self.task}

        def step(self, action):
            action = int(action)
            if not 0 <= action < len(self.ACTION_NAMES):
                raise ValueError(f"action {action} outside Discrete({len(self.ACTION_NAMES)})")
            self.slip_p = self.held if self.held is not None else self.drift.value(self.global_step)
            slip, other = self.slip_rng.random(), int(self.slip_rng.integers(len(self.ACTION_NAMES) - 1))
            executed = (other + (other >= action)) if slip < self.slip_p else action  # a different action
            if executed == 3:  # the authors' move back: turn 180 degrees, then Miniworld's forward step
                self.turn_agent(2 * self.params.sample(None, "turn_step"))  # no domain randomisation: 2 x 90
                obs, reward, terminated, truncated, info = super().step(self.actions.move_forward)
            else:
                obs, reward, terminated, truncated, info = super().step(executed)
            if self.near(self.green) or self.near(self.yellow):
                reward, terminated = (1.0 if self.near(self.green) == (self.task == 1) else -1.0), True
            if self.held is None:
                self.global_step += 1
                if self.global_step % self.steps_per_task == 0 and self.scheduled_task() != self.task:
                    truncated = True  # the task switches here: end the episode rather than flip its reward
            info = {**info, "drift": self.slip_p, "task": self.task, "executed_action": executed}
            return obs, float(reward), terminated, truncated, info

        def hold(self, drift, task=None):
            """Freeze this env at slip probability `drift` (and `task`, from the next reset), its clock stopped."""
            if not 0 <= drift <= 1:
                raise ValueError(f"slip probability must be in [0, 1], got {drift}")
            self.held, self.held_task = float(drift), task

        def release(self):
            """Undo `hold`: the drift clock and the task schedule run again from where they stopped."""
            self.held, self.held_task = None, None

        def drift_state(self):
            """The slip probability of the next step and the task of the schedule now (values never depend on
            how often the drift is queried, so reading it here changes nothing for training)."""
            if self.held is not None:
                return {"drift": self.held, "task": self.task}
            return {"drift": self.drift.value(self.global_step), "task": self.scheduled_task()}

        def state_dict(self):
            """Everything later reset() / step() outcomes depend on, as plain python / numpy objects, at any
            point, mid-episode included (the boxes never move: the agent's pose and the step count are the rest)."""
            return {"env": FOURROOMS, "drift": copy.deepcopy(self.drift), "global_step": self.global_step,
                    "task": self.task, "slip_p": self.slip_p, "held": self.held, "held_task": self.held_task,
                    "slip_rng": _rng_state(self.slip_rng), "np_random": _rng_state(self.np_random),
                    "action_space": _rng_state(self.action_space.np_random), "agent_pos": self.agent.pos.copy(),
                    "agent_dir": self.agent.dir, "step_count": self.step_count}

        def load_state_dict(self, state):
            """Restore a `state_dict()` of an env built with the same arguments; continue with step() or reset()."""
            if state["env"] != FOURROOMS:
                raise ValueError(f"state of {state['env']!r} cannot be loaded into {FOURROOMS}")
            self.drift = copy.deepcopy(state["drift"])  # our copy mutates as it is queried
            self.global_step, self.task, self.slip_p = state["global_step"], state["task"], state["slip_p"]
            self.held, self.held_task = state["held"], state["held_task"]
            self.slip_rng.bit_generator.state = state["slip_rng"]
            self.np_random.bit_generator.state = state["np_random"]
            self.action_space.np_random.bit_generator.state = state["action_space"]
            self.agent.pos, self.agent.dir = state["agent_pos"].copy(), state["agent_dir"]
            self.step_count = state["step_count"]

    return SlipperyFourRooms


_FOURROOMS_CLASS = None


def _make_fourrooms(drift, severity, seed, max_slip=0.45, task=None, tasks=(1, 2, 1, 2), steps_per_task=5_000_000,
                    max_episode_steps=4000, obs_size=84, **drift_overrides):
    global _FOURROOMS_CLASS
    if not 0 <= max_slip <= 1:
        raise ValueError(f"max_slip is a probability and must be in [0, 1], got {max_slip}")
    if task is not None:
        _choice("task", task, (1, 2))
        tasks = (task,)
    params = _drift_params(SLIP_DRIFT, drift, drift_overrides)
    if drift == "none":
        params["value"] = 0.0
    _FOURROOMS_CLASS = _FOURROOMS_CLASS or _fourrooms_class()
    return _FOURROOMS_CLASS(drift, 0.0, max_slip * SEVERITIES[severity], seed, params, tuple(tasks),
                            steps_per_task, max_episode_steps, obs_size)


# ----------------------------------------------------------------------------------------------------------
# Public entry points
# ----------------------------------------------------------------------------------------------------------
MASS_OVERRIDES = ("a_max", "episodes_per_change", *DRIFT_OVERRIDES)
FOURROOMS_OVERRIDES = ("max_slip", "task", "tasks", "steps_per_task", "max_episode_steps", "obs_size", *DRIFT_OVERRIDES)


def env_ids():
    """The short names, `fourrooms`, then every dm_control suite `domain-task`."""
    return [*BODIES, FOURROOMS, *(f"{domain}-{task}" for domain, task in _suite().ALL_TASKS)]


def check_env_id(env_id, fourrooms=True):
    """Raise ValueError (naming the short ids and a close match, if any) unless make_env knows env_id;
    fourrooms=False: a body script's check (four rooms neither accepted nor listed)."""
    if env_id in BODIES or (fourrooms and env_id == FOURROOMS):
        return
    if isinstance(env_id, str) and "-" in env_id and tuple(env_id.split("-", 1)) in _suite().ALL_TASKS:
        return
    known = [i for i in env_ids() if fourrooms or i != FOURROOMS]
    close = difflib.get_close_matches(str(env_id), known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"unknown env id {env_id!r}; valid: {', '.join(BODIES)}, {f'{FOURROOMS}, ' * fourrooms}"
                     f"or any dm_control domain-task (e.g. walker-walk){hint}")


RESUME_FLAGS = ("--resume", "--progress", "--no-progress", "--runs-dir")  # --runs-dir: ignored, the run stays put


def check_writable(folder, flag="--runs-dir"):
    """Raise a one-line ValueError unless `folder` (made later, with its parents) can be written: tried by making
    and removing a temporary folder in its nearest existing ancestor, so nothing is left behind."""
    import tempfile

    path = Path(folder).absolute()
    ancestor = next(p for p in (path, *path.parents) if p.exists())
    try:
        if not ancestor.is_dir():
            raise NotADirectoryError(f"{ancestor} is a file")
        os.rmdir(tempfile.mkdtemp(dir=ancestor, prefix=".writable-"))
    except OSError as e:
        raise ValueError(f"{flag} {folder}: cannot make a folder in {ancestor} ({e.strerror or e})") from None


def _close_flags(cls, argv):
    """The flags of cls closest to those of argv it does not have (a typo's "did you mean"), in tyro's names."""
    known = ["--help"]
    for f in dataclasses.fields(cls):
        name = f.name.replace("_", "-")
        known += [f"--{name}", f"--no-{name}"] if f.type is bool else [f"--{name}"]
    unknown = [t.split("=")[0] for t in argv if t.startswith("--") and t.split("=")[0] not in known]
    return [close for flag in unknown for close in difflib.get_close_matches(flag, known, n=1, cutoff=0.8)]


def parse_cli(cls, argv):
    """tyro.cli(cls, args=argv), its errors as one-line ValueErrors (--help stays tyro's). An int flag also
    takes a float literal of an integer (1e5, 2.5e6); with --resume, only RESUME_FLAGS (docs/runs.md)."""
    import tyro

    argv = list(argv)
    if "-h" in argv or "--help" in argv:
        return tyro.cli(cls, args=argv)
    ints = {f"--{f.name.replace('_', '-')}" for f in dataclasses.fields(cls) if f.type in (int, Optional[int])}
    for i, token in enumerate(argv):
        flag, eq, value = token.partition("=") if token.startswith("--") else (argv[i - 1] if i else "", "", token)
        if flag in ints and _integral(value):
            argv[i] = f"{flag}={_integral(value)}" if eq else _integral(value)
    text = io.StringIO()
    try:
        with contextlib.redirect_stderr(text), contextlib.redirect_stdout(text):
            args = tyro.cli(cls, args=argv)
    except SystemExit:  # tyro's box: its title, a rule, the message (wrapped), a blank line or a rule, ...
        lines = [line.strip(" \u2502\u256d\u256e\u2570\u256f") for line in text.getvalue().splitlines()]
        rules = [i for i, line in enumerate(lines) if line and set(line) <= set("-\u2500 ")]
        body = lines[rules[0] + 1:rules[1]] if len(rules) > 1 else lines
        message = " ".join(line for line in body[:body.index("")] if line) if "" in body else " ".join(body)
        message = message.removeprefix("Error parsing ") or "bad arguments"
        close = _close_flags(cls, argv)
        message += f"; did you mean {' / '.join(close)}?" if close and "unrecognized" in message.lower() else ""
        raise ValueError(f"{message[0].lower()}{message[1:]} (see --help)") from None
    others = [t.split("=")[0] for t in argv if t.startswith("-") and t.split("=")[0] not in RESUME_FLAGS]
    if getattr(args, "resume", None) is not None and others:
        raise ValueError(f"--resume continues a run with its own arguments; it takes no {', '.join(others)} "
                         f"(only --progress / --no-progress, and --runs-dir, which changes nothing: the run "
                         f"continues in its own folder)")
    return args


def _integral(text):
    """'100000' for '1e5' or '1.0e5'; None for anything else (tyro reads plain ints, and refuses the rest)."""
    try:
        value = float(text)
    except ValueError:
        return None
    return str(int(value)) if math.isfinite(value) and value == int(value) and not text.lstrip("+-").isdigit() else None


def make_env(env_id, drift="periodic", severity="severe", seed=0, **overrides):
    """A drifting env. env_id: `cheetah`, `walker`, `quadruped`, `humanoid` (their suite tasks: `BODIES`), any
    dm_control `domain-task`, or `fourrooms`. Overrides: drift `period`, `phase`, `noise_std`, `ou_theta`,
    `ou_sigma`, `ou_mu` (those the drift kind uses); bodies `a_max`, `episodes_per_change`; four rooms
    `max_slip`, `task` (one fixed task) or `tasks` + `steps_per_task`, `max_episode_steps`, `obs_size`."""
    check_env_id(env_id)
    _choice("drift", drift, DRIFTS)
    _choice("severity", severity, tuple(SEVERITIES))
    valid = FOURROOMS_OVERRIDES if env_id == FOURROOMS else MASS_OVERRIDES
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise ValueError(f"unknown override(s) {unknown} for {env_id!r}; valid: {', '.join(valid)}")
    if env_id == FOURROOMS:
        return _make_fourrooms(drift, severity, seed, **overrides)
    return _make_mass_env(env_id, drift, severity, seed, **overrides)


def start_episodes(eval_env, copies):
    """Start one evaluation episode in each of `copies` (envs built as eval_env) exactly as eval_env would start
    them one after another: eval_env resets once per copy and the copy takes over that start (its state_dict,
    held drift included), so the episodes can be stepped side by side. Returns their first observations, stacked."""
    for copy_env in copies:
        eval_env.reset()
        copy_env.unwrapped.load_state_dict(eval_env.unwrapped.state_dict())
        copy_env.unwrapped.physics_errors = 0  # end_episodes adds them to eval_env's count
    return np.stack([copy_env.unwrapped.last_obs for copy_env in copies])


def end_episodes(eval_env, copies):
    """After start_episodes' episodes: their physics errors go to eval_env's count (the one checkpointed)."""
    eval_env.unwrapped.physics_errors += sum(copy_env.unwrapped.physics_errors for copy_env in copies)


def match_drift(eval_env, train_env):
    """Freeze eval_env at train_env's current drift value (and task) for an evaluation. Reads the training
    env's state without advancing its drift clock; call it before each evaluation."""
    state = train_env.get_wrapper_attr("drift_state")()
    eval_env.get_wrapper_attr("hold")(**state)
    return state
