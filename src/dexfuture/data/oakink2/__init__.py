"""OakInk2 ingestion: the on-disk layout and task ids (:mod:`.layout`), the annotation and program files
(:mod:`.annotations`), unpickling without running code (:mod:`.safe_pickle`), MANO model files and
kinematics (:mod:`.mano`), our hand's torch kinematics
(:mod:`.hand_fk`), retargeting (:mod:`.retarget`), object meshes as entities (:mod:`.objects`) and the
conversion into a dexfuture dataset (:mod:`.convert`; ``dexfuture data convert-oakink2``). See
``docs/oakink2.md`` for what to download and the commands from raw OakInk2 to Table 1.
"""

from dexfuture.data.oakink2.layout import OakInk2Error, OakInk2Layout, TaskRef, parse_token, resolve_task_id

__all__ = ["OakInk2Error", "OakInk2Layout", "TaskRef", "parse_token", "resolve_task_id"]
