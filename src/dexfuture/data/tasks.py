"""Task identity registry: what a task *is* (its OakInk2 counterpart, verb, tool, object, split).

Identity is kept apart from how demos of a task are made: the embedded suite below has procedural
generators (:mod:`dexfuture.data.demos.tasks`, looked up by the same name), while a converted real
recording can be registered here alone and still be trained and evaluated on. The registration order
is the order of :func:`registered_tasks`, in which demos and datasets are generated (task index = position).

A converted recording's task travels with its dataset: each of its episodes' meta holds ``task_info``
(:meth:`TaskInfo.to_json`), and opening the dataset registers those tasks (:func:`register_recorded_tasks`),
so every process that reads the dataset knows them without a registry file.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, fields

TASK_SPLITS = ("train", "heldout")


@dataclass(frozen=True, kw_only=True)
class TaskInfo:
    name: str  # registry id, e.g. "cut_bread"
    paper_id: str  # the OakInk2 task it stands for, e.g. "083f7@0"
    verb: str  # cut | pour | wipe | shear | stir
    tool: str
    object: str
    split: str  # task-level split (predictor generalisation): "train" or "heldout"
    description: str = ""
    # task-completion condition (dexfuture.data.completion.events), "" = the verb's; a recorded task whose
    # entities are scanned meshes (no tagged blade/bristles/... primitives) uses "follow_relative_pose"
    condition: str = ""
    source: str = ""  # where a recorded task came from, e.g. "oakink2:<sequence token>"; "" = the embedded suite

    def __post_init__(self) -> None:
        if self.split not in TASK_SPLITS:
            raise ValueError(f"task {self.name}: split must be one of {TASK_SPLITS}")

    @property
    def completion_condition(self) -> str:
        return self.condition or self.verb

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: Mapping) -> TaskInfo:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"task_info has unknown key(s) {unknown}; known: {sorted(known)}")
        return cls(**dict(d))


_TASKS: dict[str, TaskInfo] = {}


def register_task_info(info: TaskInfo) -> TaskInfo:
    if info.name in _TASKS:
        raise ValueError(f"task {info.name!r} registered twice")
    _TASKS[info.name] = info
    return info


def get_task_info(name: str) -> TaskInfo:
    if name not in _TASKS:
        raise KeyError(f"unknown task {name!r}; registered: {', '.join(sorted(_TASKS))}")
    return _TASKS[name]


def register_recorded_tasks(infos: Iterable[Mapping]) -> list[str]:
    """Register the tasks of a converted dataset (``task_info`` dicts); a task already registered with the
    same identity is kept, one registered with a different identity is a ValueError naming both."""
    names = []
    for d in infos:
        info = TaskInfo.from_json(d)
        have = _TASKS.get(info.name)
        if have is None:
            register_task_info(info)
        elif have != info:
            raise ValueError(f"task {info.name!r}: the dataset's task_info {info.to_json()} differs from the "
                             f"registered {have.to_json()}")  # fmt: skip
        names.append(info.name)
    return names


def registered_tasks(split: str | None = None, *, recorded: bool = False) -> list[str]:
    """Names of the registered tasks (of task-level ``split``, None = all), in registration order: the
    embedded suite, plus with ``recorded`` the tasks registered from converted datasets (which have no demo
    generator, so "all tasks" of a generating command never includes them)."""
    return [n for n, t in _TASKS.items() if (split is None or t.split == split) and (recorded or not t.source)]


def demo_split(seed: int) -> str:
    """Demo-level split: every 5th seed is a held-out demo (20 %), the rest are training demos."""
    return "heldout" if seed % 5 == 4 else "train"


# The embedded suite: counterparts of eight OakInk2 bimanual tool-use primitives (paper Table 1).
for _info in (
    TaskInfo(name="cut_bread", paper_id="083f7@0", verb="cut", tool="chop knife", object="bread", split="train",
             description="saw a chop knife across a loaf held down by the left hand"),
    TaskInfo(name="cut_apple", paper_id="9fc3e@0", verb="cut", tool="fruit knife", object="apple", split="heldout",
             description="saw a fruit knife across an apple held by the left hand"),
    TaskInfo(name="pour_mug", paper_id="1292e@0", verb="pour", tool="mug", object="mug", split="train",
             description="pour from a mug held by its handle into a second mug the left hand holds up"),
    TaskInfo(name="shear_paper", paper_id="e1fa6@0", verb="shear", tool="scissors", object="paper", split="train",
             description="snip along the edge of a sheet held up by the left hand, scissors upright, away from the "
                         "viewer"),
    TaskInfo(name="shear_paper_b", paper_id="9bb17@5", verb="shear", tool="scissors", object="paper",
             split="heldout", description="cut a curve along the bottom edge of a sheet hanging from the left hand, "
                                          "scissors flat, palm up"),
    TaskInfo(name="stir_bowl", paper_id="cde36@1", verb="stir", tool="spoon", object="bowl", split="train",
             description="stir circles with a spoon in a bowl held steady by the left hand"),
    TaskInfo(name="wipe_board_big", paper_id="817fb@0", verb="wipe", tool="big brush", object="whiteboard",
             split="train", description="wipe a whiteboard held (tilted up or pinned flat) by the left hand with a "
                                        "big brush"),
    TaskInfo(name="wipe_board_small", paper_id="fc88d@0", verb="wipe", tool="small brush", object="whiteboard",
             split="train", description="wipe a whiteboard held (tilted up or pinned flat) by the left hand with a "
                                        "small brush"),
):  # fmt: skip
    register_task_info(_info)
del _info
