"""Names of the dataset features (columns) CRAFT reads and writes, one definition each.

lerobot's own, re-exported from ``lerobot.utils.constants``: ``OBS_STATE``, ``ACTION``,
``REWARD``, ``DONE`` and ``SUCCESS``. Ours, which lerobot has no name for: the privileged goal,
the action noise of a collection, the index columns that place a frame in its collection, and
the columns of ``craft collect --relabel K``.

Importing this module imports lerobot, and with it torch: :mod:`craft_data.rollout`, which the
environment workers of :mod:`craft_data.vector_env` import, imports it where it is used.
"""

from __future__ import annotations

# re-exported (``as``): the rest of CRAFT imports them from here
from lerobot.utils.constants import ACTION as ACTION
from lerobot.utils.constants import DONE as DONE
from lerobot.utils.constants import OBS_STATE as OBS_STATE
from lerobot.utils.constants import REWARD as REWARD
from lerobot.utils.constants import SUCCESS as SUCCESS

# Privileged: where the hidden goal was. For probes and analysis, never a model input.
OBS_GOAL = "observation.goal"
# the scale of the noise a collection's actions were executed with
ACTION_NOISE = "action_noise"

# where a frame sits in the collection
VARIATION_INDEX = "variation_index"
META_EPISODE_INDEX = "meta_episode_index"
EPISODE_IN_META = "episode_in_meta"

# ``craft collect --relabel K``: the rewards, goals and variations of K other variations of the
# frame's task, the same states relabelled (BOReL's reward relabelling)
REWARD_RELABEL = "next.reward_relabel"
OBS_GOAL_RELABEL = "observation.goal_relabel"
VARIATION_INDEX_RELABEL = "variation_index_relabel"
RELABEL_COLUMNS = (REWARD_RELABEL, OBS_GOAL_RELABEL, VARIATION_INDEX_RELABEL)
