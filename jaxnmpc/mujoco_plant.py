"""MuJoCo as the plant: the paper's arm in MJCF, integrated by MuJoCo between samples while
`controller.step` decides every T.

The MJCF is generated from `ArmParams` (`mjcf`), so other parameters work; the paper's arm ships
as `assets/arm.xml`. The mapping of eq. (2) onto MuJoCo's joint armature, damping and motor
gear, and the inertias that match `dynamics` exactly, are derived in docs/model.md ("MuJoCo
mapping"). Contacts are off: obstacles are mocap bodies, moved each sample, which the arm must
avoid by control, and the Trace measures the clearance with the project's geometry.

`mujoco` is an optional extra (`pip install jaxnmpc[mujoco]`): only this module imports it, and
only inside the functions that need it; `mjcf` works without it.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxnmpc import closed_loop, nmpc, predictor
from jaxnmpc.params import ArmParams
from jaxnmpc.scenarios import Scenario

ARM_ASSET = Path(__file__).parent / "assets" / "arm.xml"
TIMESTEP = 0.002  # [s] MuJoCo's step: 250 per sampling period of 0.5 s
# A thin rod has no inertia about its own axis, which MuJoCo does not accept for a moving body:
# this fraction of its transverse inertia stands in (it adds < 1e-10 kg m^2 to M).
AXIAL_FRACTION = 1e-9
_SAMPLE = jax.jit(closed_loop.sample)  # one wrapper, so repeated runs share its compilations


def _num(x) -> str:
    """The shortest decimal that reads back as the same float64 (MuJoCo parses with strtod)."""
    return repr(float(x))


def _vec(xs) -> str:
    return " ".join(_num(x) for x in np.ravel(xs))


def _joint_attributes(params: ArmParams, i: int) -> str:
    """armature = J_m / r^2, damping = (B_m + K_E K_T / R_a) / r^2 + viscous; Coulomb friction
    becomes MuJoCo's frictionloss (a hard Coulomb limit, not the tanh-smoothed one)."""
    r = float(params.gear[i])
    armature = float(params.J_m[i]) / r**2
    damping = ((float(params.B_m[i]) + float(params.K_E[i]) * float(params.K_T[i])
                / float(params.R_a[i])) / r**2 + float(params.viscous[i]))
    attrs = f'armature="{_num(armature)}" damping="{_num(damping)}"'
    if float(params.coulomb[i]) > 0:
        attrs += f' frictionloss="{_num(params.coulomb[i])}"'
    return attrs


def mjcf(params: ArmParams, scenario: Scenario | None = None, timestep: float = TIMESTEP) -> str:
    """The arm (and the scenario's obstacles as mocap bodies) as an MJCF document.

    Args:
      params: the arm (concrete values).
      scenario: adds one mocap sphere per sphere slot (at its position at t = 0, hidden when
        masked) and one mocap box per box slot; None for the arm alone.
      timestep: MuJoCo's integration step [s] (RK4).
    """
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    l, m, rad = p.lengths, p.masses, p.radii
    i1 = 2.0 / 3.0 * m[0] * l[0] ** 2  # link 1 about its own vertical axis, as dynamics.py
    rods = [m[i] * l[i] ** 2 / 12.0 for i in range(4)]  # thin rod about its centre, transverse
    ind = "  "

    def link(i: int, depth: int, pos: float) -> str:
        pad = ind * depth
        inertia = _vec([AXIAL_FRACTION * rods[i], rods[i], rods[i]])
        inner = (link(i + 1, depth + 1, l[i]) if i < 3
                 else f'{pad}{ind}<site name="tip" pos="{_num(l[3])} 0 0" size="0.01"/>\n')
        return (f'{pad}<body name="link{i + 1}" pos="{_num(pos)} 0 0">\n'
                # joints 2-4 turn about -y: at q1 = 0 a positive angle raises the link (eq. 1)
                f'{pad}{ind}<joint name="joint{i + 1}" axis="0 -1 0" '
                f'{_joint_attributes(p, i)}/>\n'
                f'{pad}{ind}<inertial pos="{_num(l[i] / 2)} 0 0" mass="{_num(m[i])}" '
                f'diaginertia="{inertia}"/>\n'
                f'{pad}{ind}<geom name="link{i + 1}" type="capsule" '
                f'fromto="0 0 0 {_num(l[i])} 0 0" size="{_num(rad[i])}" rgba="0.3 0.5 0.8 1"/>\n'
                f'{inner}{pad}</body>\n')

    obstacles = ""
    if scenario is not None:
        centers = np.asarray(scenario.sphere_centers[0], np.float64)
        for j, (c, r, live) in enumerate(zip(centers, np.asarray(scenario.sphere_radius),
                                             np.asarray(scenario.sphere_mask), strict=True)):
            obstacles += (f'{ind * 2}<body name="sphere{j}" mocap="true" pos="{_vec(c)}">\n'
                          f'{ind * 3}<geom type="sphere" size="{_num(r)}" '
                          f'rgba="0.9 0.3 0.2 {1.0 if live else 0.0}"/>\n{ind * 2}</body>\n')
        b = scenario.boxes
        for j, live in enumerate(np.asarray(scenario.box_mask)):
            rot = np.asarray(b.rotation[j], np.float64)
            obstacles += (f'{ind * 2}<body name="box{j}" mocap="true" '
                          f'pos="{_vec(b.center[j])}" xyaxes="{_vec(rot[:, 0])} '
                          f'{_vec(rot[:, 1])}">\n'
                          f'{ind * 3}<geom type="box" size="{_vec(b.half_extents[j])}" '
                          f'rgba="0.4 0.7 0.3 {1.0 if live else 0.0}"/>\n{ind * 2}</body>\n')
    motors = "".join(
        f'{ind * 2}<motor name="motor{i + 1}" joint="joint{i + 1}" '
        # torque = K_T i / r with i = V / R_a; the back-EMF is in the joint's damping
        f'gear="{_num(p.K_T[i] / (p.gear[i] * p.R_a[i]))}" ctrlrange="-24 24"/>\n'
        for i in range(4))
    return (
        '<mujoco model="jaxnmpc_arm">\n'
        '  <!-- generated by jaxnmpc.mujoco_plant.mjcf from ArmParams; docs/model.md -->\n'
        '  <compiler angle="radian" autolimits="true"/>\n'
        f'  <option timestep="{_num(timestep)}" integrator="RK4" gravity="0 0 {_num(-p.g)}">\n'
        '    <flag contact="disable"/>\n'
        '  </option>\n'
        '  <default>\n'
        '    <geom contype="0" conaffinity="0"/>\n'
        '  </default>\n'
        '  <worldbody>\n'
        '    <light pos="0 0 3" dir="0 0 -1"/>\n'
        f'    <geom name="floor" type="plane" pos="0 0 {_num(-l[0])}" size="2 2 0.1" '
        'rgba="0.8 0.8 0.8 1"/>\n'
        '    <body name="link1" pos="0 0 0">\n'
        f'      <joint name="joint1" axis="0 0 1" {_joint_attributes(p, 0)}/>\n'
        # link 1 only spins about z, through its centre of mass: only I_zz enters M; the
        # transverse entries equal it so that MuJoCo's triangle inequality holds
        f'      <inertial pos="0 0 {_num(-l[0] / 2)}" mass="{_num(m[0])}" '
        f'diaginertia="{_vec([i1, i1, i1])}"/>\n'
        f'      <geom name="link1" type="capsule" fromto="0 0 {_num(-l[0])} 0 0 0" '
        f'size="{_num(rad[0])}" rgba="0.5 0.5 0.5 1"/>\n'
        f'{link(1, 3, 0.0)}'
        '    </body>\n'
        f'{obstacles}'
        '  </worldbody>\n'
        '  <actuator>\n'
        f'{motors}'
        '  </actuator>\n'
        '</mujoco>\n')


def write_arm_asset(path: Path = ARM_ASSET) -> None:
    """Regenerate the shipped `assets/arm.xml` (the paper's arm, no obstacles)."""
    path.write_text(mjcf(ArmParams.paper()))


def load(params: ArmParams, scenario: Scenario | None = None, timestep: float = TIMESTEP):
    """(mujoco.MjModel, mujoco.MjData) of `mjcf(params, scenario, timestep)`."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(mjcf(params, scenario, timestep))
    return model, mujoco.MjData(model)


def full_mass_matrix(model, data) -> np.ndarray:
    """MuJoCo's joint-space inertia, armature included: (nv, nv). Needs mj_forward first."""
    import mujoco

    M = np.zeros((model.nv, model.nv))
    if hasattr(data, "qM"):  # MuJoCo 3: the sparse form is a field of MjData
        mujoco.mj_fullM(model, M, data.qM)
    else:  # MuJoCo 4
        mujoco.mj_fullM(model, data, M)
    return M


def set_state(data, x) -> None:
    """Write x = (q, qd) (8,) into qpos, qvel."""
    x = np.asarray(x, np.float64)
    data.qpos[:4] = x[:4]
    data.qvel[:4] = x[4:]


def get_state(data) -> np.ndarray:
    """(q, qd) (8,) from qpos, qvel."""
    return np.concatenate([data.qpos[:4], data.qvel[:4]])


def move_obstacles(data, scenario: Scenario, k: int) -> None:
    """Put the mocap spheres where the scenario has them at sample k (the boxes stay)."""
    S = scenario.sphere_radius.shape[0]
    data.mocap_pos[:S] = np.asarray(scenario.sphere_centers[k], np.float64)


def compile_sample(scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams,
                   key: jax.Array, predictor_config: predictor.PredictorConfig | None = None,
                   measurement: closed_loop.Measurement | None = None):
    """`closed_loop.sample` (measure -> controller.step -> record) compiled ahead of time for
    this scene's shapes: the controller part of `simulate`, to time its compilation apart."""
    meas = closed_loop.Measurement() if measurement is None else measurement
    init = closed_loop.initial_state(scenario, config, params, key, predictor_config)
    return _SAMPLE.lower(
        scenario, params, params, meas, init.x, init.controller, init.key,
        jnp.zeros((), jnp.int32)).compile()


def simulate(scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams, key: jax.Array,
             predictor_config: predictor.PredictorConfig | None = None,
             measurement: closed_loop.Measurement | None = None, timestep: float = TIMESTEP,
             sample=None) -> closed_loop.Trace:
    """The closed loop with MuJoCo integrating the arm between samples: the same Trace (and so
    the same metrics and figures) as `closed_loop.simulate`, its leaves NumPy arrays.

    Each sample: move the mocap obstacles, `closed_loop.sample` (jitted: measure ->
    `controller.step` -> record), hold V in `data.ctrl` over T with `mj_step`. The same key
    gives the same predictor initialisation and measurement faults as `closed_loop.simulate`.

    Args:
      scenario, config, params, key, predictor_config, measurement: as `closed_loop.simulate`;
        MuJoCo's arm is built from `params` (the controller's model is the plant).
      timestep: MuJoCo's step [s]; T must be a whole number of them.
      sample: the compiled sampler from `compile_sample` (default: compiled on first use).
    """
    import mujoco

    T = float(scenario.T)
    n_sub = int(round(T / timestep))
    if n_sub < 1 or abs(n_sub * timestep - T) > 1e-9 * T:
        raise ValueError(f"timestep: the sampling period T = {T} s must be a whole number of "
                         f"MuJoCo steps, got timestep = {timestep}")
    meas = closed_loop.Measurement() if measurement is None else measurement
    model, data = load(params, scenario, timestep)
    state = closed_loop.initial_state(scenario, config, params, key, predictor_config)
    dtype = state.x.dtype
    set_state(data, state.x)
    mujoco.mj_forward(model, data)
    run = _SAMPLE if sample is None else sample
    ctl, key, x = state.controller, state.key, state.x
    rows = []
    for k in range(scenario.steps):
        move_obstacles(data, scenario, k)
        ctl, key, V, rec = run(scenario, params, params, meas, x, ctl, key,
                               jnp.asarray(k, jnp.int32))
        data.ctrl[:4] = np.asarray(V, np.float64)
        mujoco.mj_step(model, data, nstep=n_sub)
        x = jnp.asarray(get_state(data), dtype)
        rows.append(rec)
    return jax.tree.map(lambda *r: np.stack([np.asarray(v) for v in r]), *rows)


def timed(scenario: Scenario, config: nmpc.NMPCConfig, params: ArmParams, key: jax.Array,
          **kwargs) -> tuple[closed_loop.Trace, float, float]:
    """(trace, compile_s, run_s) of `simulate`, compilation timed apart."""
    t0 = time.perf_counter()
    sample = compile_sample(scenario, config, params, key, kwargs.get("predictor_config"),
                            kwargs.get("measurement"))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    trace = simulate(scenario, config, params, key, sample=sample, **kwargs)
    return trace, compile_s, time.perf_counter() - t0
