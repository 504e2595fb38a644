"""Task identity registry vs demo generator registry: a recorded task is a task without a generator."""

import pytest

from dexfuture.data import tasks as task_registry
from dexfuture.data.demos.generate import GenerateConfig, generate_dataset, make_demo, resolve_tasks, scene_config
from dexfuture.data.demos.tasks import TaskGenerator, get_generator, register_generator, registered_generators
from dexfuture.data.tasks import TaskInfo, get_task_info, register_task_info, registered_tasks

RECORDED = TaskInfo(name="oakink2_083f7_0", paper_id="083f7@0", verb="cut", tool="chop knife", object="bread",
                    split="train", description="a converted OakInk2 recording")  # fmt: skip


@pytest.fixture
def recorded_task(monkeypatch):
    """RECORDED registered for one test only (the registry is restored afterwards; a conversion test earlier in
    the session may have registered a task of the same name)."""
    others = {k: v for k, v in task_registry._TASKS.items() if k != RECORDED.name}
    monkeypatch.setattr(task_registry, "_TASKS", others)
    return register_task_info(RECORDED)


def test_every_embedded_task_has_a_generator_in_registry_order():
    assert registered_generators() == registered_tasks()
    assert registered_tasks()[:2] == ["cut_bread", "cut_apple"]  # demos and datasets are generated in this order
    assert all(get_generator(n).name == n for n in registered_tasks())


def test_recorded_task_has_identity_but_no_generator(recorded_task, tmp_path):
    assert get_task_info("oakink2_083f7_0") is recorded_task
    assert registered_tasks()[-1] == "oakink2_083f7_0" and "oakink2_083f7_0" in registered_tasks("train")
    assert "oakink2_083f7_0" not in registered_generators()
    assert resolve_tasks("cut_bread,oakink2_083f7_0") == ["cut_bread", "oakink2_083f7_0"]  # a task to train on
    with pytest.raises(KeyError) as e:
        get_generator("oakink2_083f7_0")
    msg = e.value.args[0]
    assert "\n" not in msg and msg.startswith("task 'oakink2_083f7_0' has no demo generator")
    assert "cut_bread" in msg  # names the tasks that have one
    with pytest.raises(KeyError, match="no demo generator"):
        make_demo("oakink2_083f7_0", 0, scene_config(64))
    with pytest.raises(KeyError, match="no demo generator"):  # before anything is written
        generate_dataset(tmp_path / "ds", GenerateConfig(tasks=("oakink2_083f7_0",), render=False), progress=False)
    assert not (tmp_path / "ds").exists() and not list(tmp_path.iterdir())


def test_unknown_task_is_named_by_both_registries():
    for lookup in (get_task_info, get_generator):
        with pytest.raises(KeyError) as e:
            lookup("juggle")
        assert e.value.args[0].startswith("unknown task 'juggle'; registered: ")


def test_registration_is_checked(recorded_task):
    with pytest.raises(ValueError, match="registered twice"):
        register_task_info(RECORDED)
    with pytest.raises(ValueError, match="split must be one of"):
        TaskInfo(name="x", paper_id="x@0", verb="cut", tool="knife", object="bread", split="test")
    with pytest.raises(KeyError, match="unknown task 'juggle'"):  # a generator needs a registered task
        register_generator(TaskGenerator(name="juggle", make_entities=lambda rng: [], generate=lambda *a: None))
    with pytest.raises(ValueError, match="registered twice"):
        register_generator(get_generator("cut_bread"))
    with pytest.raises(TypeError):  # keyword-only: six strings in a row are easy to swap
        TaskInfo("x", "x@0", "cut", "knife", "bread", "train")
