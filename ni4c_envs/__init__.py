"""ni4c_envs: a Gymnasium suite of nonlinear plants with a black-box dynamics API.

``import ni4c_envs`` registers ``NLinkPendulum-v0``, ``CartPole-NI4C-v0``, ``VehiclePath-v0``
and ``NLinkPendulumTrack-v0``. Bring your own plant with ``ControlEnv(ControlSystem(...))``.
"""

from gymnasium.envs.registration import register, registry

from ni4c_envs.env import ControlEnv, ControlVectorEnv, control_env
from ni4c_envs.system import ControlSystem, EquilibriumWarning
from ni4c_envs.wrappers import ZeroInputQuery

__all__ = [
    "ControlSystem",
    "ControlEnv",
    "ControlVectorEnv",
    "ZeroInputQuery",
    "EquilibriumWarning",
    "ENV_IDS",
    "control_env",
]

_ENVS = {
    "NLinkPendulum-v0": "n_link_pendulum:NLinkPendulum",
    "CartPole-NI4C-v0": "cartpole:CartPole",
    "VehiclePath-v0": "vehicle:VehiclePath",
    "NLinkPendulumTrack-v0": "n_link_pendulum_track:NLinkPendulumTrack",
}
ENV_IDS = tuple(_ENVS)

for _env_id, _target in _ENVS.items():
    if _env_id not in registry:
        register(
            id=_env_id,
            entry_point=f"ni4c_envs.{_target}Env",
            vector_entry_point=f"ni4c_envs.{_target}VectorEnv",
            max_episode_steps=200,
        )
