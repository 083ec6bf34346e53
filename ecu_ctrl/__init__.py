"""ECU side: the BTMS controllers and what they need (control model, preview, identification),
the controller registry and the ECU application that MIL and the ECU node both run.

Never imports plant_sim; runs as its own OS process (ecu_ctrl.node) or inside the MIL runner.
"""
from .control_model import ControlModelParams
from .controller import Command, Controller, Measurement, Preview, SolverStatus
from .cost import closed_loop_cost, stage_cost
from .ev_model import EvModelParams
from .nmpc_config import NmpcConfig

__all__ = [
    "Command", "ControlModelParams", "Controller", "EvModelParams", "Measurement",
    "NmpcConfig", "Preview", "SolverStatus", "closed_loop_cost", "stage_cost",
]
