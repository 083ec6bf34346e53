"""The rig's CAN contract: ``btms.dbc`` and the codec both processes use."""
from dbc.codec import (
    COUNTER_MODULO,
    DEFAULT_DBC_PATH,
    REJECT_REASONS,
    TIMEOUT_CYCLES,
    CodecError,
    Frame,
    LogReport,
    MessageLogStats,
    MessageMonitor,
    Packer,
    check_log,
    crc8_j1850,
    cycle_time_s,
    e2e_crc,
    load_database,
    message_names,
    signal_range,
)

__all__ = [
    "COUNTER_MODULO", "DEFAULT_DBC_PATH", "REJECT_REASONS", "TIMEOUT_CYCLES",
    "CodecError", "Frame", "LogReport", "MessageLogStats", "MessageMonitor", "Packer",
    "check_log", "crc8_j1850", "cycle_time_s", "e2e_crc", "load_database",
    "message_names", "signal_range",
]
