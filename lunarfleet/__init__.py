"""The console — the `lunarfleet` command (`cli.py`), one module per operator command, the one
fleet starter (`fleet.py`) — and the Python API for notebooks: `lunarfleet.evaluate(...)` and
`lunarfleet.launch(...)` run those commands and return dataclasses (`api.py`)."""
from lunarfleet.api import Episode, EvalResult, LaunchResult, LunarFleetError, evaluate, launch

__all__ = ["evaluate", "launch", "EvalResult", "LaunchResult", "Episode", "LunarFleetError"]
