"""Robot-side client of the FAVLA policy server: numpy + websockets + msgpack, no JAX.

``PolicyClient`` (openpi-compatible ``infer`` and FAVLA streaming ``reset`` / ``step`` / ``send_obs`` / ``recv``),
``RobotLoop`` (a fixed-rate control clock), ``ForceWindows`` (the model's force windows, for ``infer``) and the
wire format (``wire.packb`` / ``wire.unpackb``, openpi-client's msgpack-numpy maps). See ``docs/deploy.md``.
"""

from favla_client.client import PolicyClient, ServerError, sim_obs_to_wire
from favla_client.force import ForceWindows
from favla_client.loop import LoopStats, RobotLoop
from favla_client.wire import WireError, packb, unpackb

__all__ = ["PolicyClient", "ServerError", "RobotLoop", "LoopStats", "ForceWindows", "WireError", "packb", "unpackb",
           "sim_obs_to_wire"]
