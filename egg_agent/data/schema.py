"""The on-disk dataset format shared by sim demos and imported real logs (docs/design.md, "Data schema").

Layout of a dataset directory::

    <root>/meta.json              dataset index, written atomically after every episode
    <root>/episodes/000000/       one episode: a memory-mapped TensorDict (tensordict's ``memmap_``),
    <root>/episodes/000000/episode.json   that episode's metadata (written before the folder is renamed in)
    <root>/cache/                 derived data (concatenated storage, CAE features, normaliser), rebuildable

Keys of an episode TensorDict (batch size [T]); optional ones may be absent::

    ("observation", "image", "whole"|"trimmed")    uint8   [T, 3, H, W]   optional
    ("observation", "feature", "whole"|"trimmed")  float32 [T, 20|30]     optional (CAE features)
    ("observation", "joint_angle")                 float32 [T, 7]
    ("observation", "joint_torque")                float32 [T, 7]         optional
    ("observation", "tactile")                     float32 [T, 4]         optional
    "action"                                       float32 [T, 7]
    "episode"                                      int64   [T]
    ("next", "done"|"terminated"|"truncated")      bool    [T, 1]
    ("scene", "doneness"|"pan_occlusion"|"raw"|"turner_tip") float32 [T, 1|1|1|3]  optional (collect.scene_measures)
    any extra tensor key (e.g. "expert_phase" int64 [T])
"""

from __future__ import annotations

FORMAT = "egg_agent.dataset"
VERSION = 1
EPISODES_DIR = "episodes"
EPISODE_META = "episode.json"
META = "meta.json"
ID_WIDTH = 6

VIEWS = ("whole", "trimmed")
FEATURE_DIMS = {"whole": 20, "trimmed": 30}

JOINT = ("observation", "joint_angle")
TORQUE = ("observation", "joint_torque")
TACTILE = ("observation", "tactile")
ACTION = "action"
EPISODE = "episode"
IS_INIT = "is_init"
DONE = ("next", "done")
TERMINATED = ("next", "terminated")
TRUNCATED = ("next", "truncated")
FLAGS = (DONE, TERMINATED, TRUNCATED)


def image_key(view: str) -> tuple[str, str, str]:
    return ("observation", "image", view)


def feature_key(view: str) -> tuple[str, str, str]:
    return ("observation", "feature", view)


#: Widths of the sensor entries.
WIDTHS = {JOINT: 7, TORQUE: 7, TACTILE: 4, ACTION: 7}

#: IO modalities in the paper's T[t] order (HELPERS_CONTEXT "IO vector convention").
IO_ORDER = ("image_whole", "image_trimmed", "torque", "tactile", "motor")


def key_str(key) -> str:
    """("observation", "joint_angle") -> "observation/joint_angle" (as stored in meta.json)."""
    return key if isinstance(key, str) else "/".join(key)


def str_key(s: str):
    parts = tuple(s.split("/"))
    return parts[0] if len(parts) == 1 else parts


def episode_dirname(ep_id: int) -> str:
    return f"{int(ep_id):0{ID_WIDTH}d}"


def modalities_of(keys: set[str]) -> dict[str, dict]:
    """Which IO modalities a set of stored keys (``key_str`` form) provides, and how."""
    out = {}
    for view in VIEWS:
        img, feat = key_str(image_key(view)) in keys, key_str(feature_key(view)) in keys
        if img or feat:
            out[f"image_{view}"] = {"images": img, "features": feat}
    if key_str(TORQUE) in keys:
        out["torque"] = {}
    if key_str(TACTILE) in keys:
        out["tactile"] = {}
    if key_str(JOINT) in keys:
        out["motor"] = {}
    return {k: out[k] for k in IO_ORDER if k in out}
