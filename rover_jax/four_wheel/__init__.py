"""The general-motion rover (docs/model.md section 9, paper section 5): four driven and steered
wheels, body in the horizontal plane.

API (wheel order fl, fr, rl, rr everywhere):
- params: `FourWheelParams` (pytree of scalar leaves m, I_z, L_F, L_B, W_L, W_R, h_cg, R_F,
  R_R, J_wF, J_wR, mu, C_x, C_y, g, v_eps, tau_lt), `preset(name, overrides)`,
  `paper_four_wheel_params(**overrides)`, `PARAM_NAMES`, `parse_assignments` (--set).
- state: `FourWheelState(q (7,) = (X, Y, yaw, phi_fl, phi_fr, phi_rl, phi_rr),
  qd (7,) = their rates (X', Y' world frame, yaw', spin rates w_i), acc (2,) lagged
  body-frame acceleration for load transfer, zero without it)`; `initial_state(params, v0)`.
- command (8,) = (4 wheel channels, delta (4,) steering [rad]), through a law:
  `OpenLoop4` (channels are torques [N m]) or `ForceLoop4(K_F)` (channels are desired
  longitudinal tyre forces [N]). A law has wheel_torques(command, F_x) and steering(command).
- reference: `FourWheelRef(normal_load (4,))` = `reference(params)` (static load split).
- step: `imex_step(params, ref, terrain, law, command, state, dt, classic=False,
  load_transfer=False)`, `rk4_step` (same signature), `SCHEMES`.
- rollout: `rover_jax.rollout(params, terrain, state0, inputs, rover=FOUR_WHEEL, ...)`
  (or `four_wheel_rover(load_transfer=True)`); records default to `measurements`, the
  log channels x, y, yaw, vx, vy, yaw_rate, omega_*, fx_*, fy_*, fz_*, torque_*, steer_*.
- physics: `model.evaluate` (tyre forces, torques, accelerations), `model.rates`,
  `model.kinetic_energy`, `model.power_terms`, `model.wheel_velocities`.
- command line: `rover-jax simulate --rover four-wheel` (rover_jax/cli/simulate_four_wheel.py:
  --excite program, --torque T_FL,T_FR,T_RL,T_RR with --steer D_F,D_R, --inputs LOG replay) and
  `rover-jax identify --rover four-wheel LOG` (each rover's identification.py).

- `rover-jax tune / sweep / montecarlo --rover four-wheel` (its `rovers.Tuning`).

Not built: the suspension corner per wheel (z, pitch, roll, susp_* of the log schema) and
non-flat terrain.
"""

from .actuators import ForceLoop4 as ForceLoop4
from .actuators import OpenLoop4 as OpenLoop4
from .integrators import SCHEMES as SCHEMES
from .integrators import imex_step as imex_step
from .integrators import rk4_step as rk4_step
from .model import WHEELS as WHEELS
from .model import FourWheelRef as FourWheelRef
from .model import FourWheelState as FourWheelState
from .model import kinetic_energy as kinetic_energy
from .params import PARAM_NAMES as PARAM_NAMES
from .params import FourWheelParams as FourWheelParams
from .params import paper_four_wheel_params as paper_four_wheel_params
from .params import parse_assignments as parse_assignments
from .params import preset as preset
from .rover import FOUR_WHEEL as FOUR_WHEEL
from .rover import INPUTS as INPUTS
from .rover import OUTPUTS as OUTPUTS
from .rover import four_wheel_rover as four_wheel_rover
from .rover import measurements as measurements
from .statics import initial_state as initial_state
from .statics import reference as reference
