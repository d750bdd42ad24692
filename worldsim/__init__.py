"""The simulated world: terrain, rules, rewards, observations, the batch engine, DEM import, the envs,
and the world server process (`server.py`, the one module here that talks on the radio)."""
from .config import PRESETS, SELECTION_SEEDS, VALIDATION_SEEDS, ConfigError, WorldConfig, preset
from .engine import N_ACTIONS, Action, Event, InvalidActionError, Phase, StepResult, World
from .maps import FREE, LARGE, SMALL, Map, MapError, generate
from .metrics import EpisodeMetrics
from .rewards import Rewards

__all__ = ["PRESETS", "SELECTION_SEEDS", "VALIDATION_SEEDS", "ConfigError", "WorldConfig", "preset", "N_ACTIONS",
           "Action", "Event", "InvalidActionError", "Phase", "StepResult", "World", "FREE", "LARGE", "SMALL", "Map",
           "MapError", "generate", "EpisodeMetrics", "Rewards"]
