"""Simulation speed figures (prints them; not a test).

    python benchmarks/sim.py [--envs 16] [--seconds 3]

- physics steps/s of the bimanual scene with the tool and object in contact (hands holding them);
- env control steps/s for a batch of envs stepped on all cores (BatchedSim, 60 Hz, 4 substeps);
- ratio env control step ÷ raw mj_step work for the same step (overhead of our stepping layer);
- the tracking env (observations, targets, reward, metrics, resets) next to the bare batched physics of the
  same work in the same run: every control step's physics re-run with ``BatchedSim.step`` alone from exactly
  the state the env stepped from, with the env's controls (ratio = env time ÷ bare time; the env's reset
  settling counts as env work), over the whole suite and over one task;
- the physics backends side by side (``--backends c,mjwarp``, ``--backend-envs 2,16``): per backend and batch
  size, the batched physics alone (``sim.step`` holding the grasps of one task's demos) and the tracking env
  (zero residual on demo targets), env control steps/s, in one run; for MuJoCo Warp also the device stepping
  alone (no copies back to the host mirrors). Warp runs on its CPU device here, on the GPU where one is;
- render ms/frame at 224×224 (EGL, shadows/reflections off);
- demos generated per minute (kinematics + plausibility + RGB), and without RGB.
"""

from __future__ import annotations

import argparse
import functools
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from dexfuture.data.demos.base import record_demo  # noqa: E402
from dexfuture.data.demos.generate import make_demo, scene_config  # noqa: E402
from dexfuture.data.tasks import registered_tasks  # noqa: E402
from dexfuture.sim.physics import BatchedSim  # noqa: E402
from dexfuture.sim.render import EgoRenderer  # noqa: E402


def _held_state(scene, demo, data, t):
    scene.set_configuration(
        data, wrist_pos=demo.wrist_pos[t], wrist_quat=demo.wrist_quat[t], joint_pos=demo.joint_pos[t],
        entity_pos=demo.entity_pos[t], entity_quat=demo.entity_quat[t],
    )  # fmt: skip
    data.ctrl[scene.actuator_ids.reshape(-1)] = demo.joint_pos[t].reshape(-1) + 0.1  # squeeze


_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def _recording_step(sim_step, recorded: list, sim: BatchedSim, fingers, after=None, **wrist) -> None:
    """``BatchedSim.step`` that first records each env's scene and full integration state and the controls."""
    states = []
    for s, d in zip(sim.scenes, sim.datas):
        buf = np.empty(mujoco.mj_stateSize(s.model, _STATE))
        mujoco.mj_getState(s.model, d, buf, _STATE)
        states.append(buf)
    wrist_copy = {k: np.copy(v) if isinstance(v, np.ndarray) else tuple(np.copy(x) for x in v)
                  for k, v in wrist.items()}  # fmt: skip
    recorded.append((list(sim.scenes), states, fingers.copy(), wrist_copy))
    sim_step(fingers, after=after, **wrist)


def _restore(sim: BatchedSim, scenes: list, states: list) -> None:
    for i, (scene, buf) in enumerate(zip(scenes, states)):
        if sim.scenes[i] is not scene:
            sim.replace(i, scene)
        mujoco.mj_setState(scene.model, sim.datas[i], buf, _STATE)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--task", default="cut_bread")
    ap.add_argument("--steps", type=int, default=300, help="control steps of the tracking-env comparison")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of the env and of the bare physics")
    ap.add_argument("--chunk", type=int, default=25, help="env steps timed before each bare twin")
    ap.add_argument("--backends", default="c,mjwarp", help="physics backends compared side by side")
    ap.add_argument("--backend-envs", default="2,16", help="batch sizes of the backend comparison")
    ap.add_argument("--only-backends", action="store_true", help="print the backend comparison only")
    ap.add_argument("--device-envs", default="", help="MuJoCo Warp device stepping alone at these batch sizes "
                    "(one demo's settled state in every world; e.g. 1024,4096 on a GPU)")
    args = ap.parse_args()
    print(f"cores: {os.cpu_count()}  mujoco {mujoco.__version__}  task {args.task}")
    backend_table(args.task, args.backends.split(","), [int(n) for n in args.backend_envs.split(",")], args.seconds)
    if args.device_envs:
        device_table(args.task, [int(n) for n in args.device_envs.split(",")], args.seconds)
    if args.only_backends:
        return

    scene, demo = make_demo(args.task, 0, scene_config(224))
    data = mujoco.MjData(scene.model)
    _held_state(scene, demo, data, 0)
    mujoco.mj_forward(scene.model, data)
    n, t0 = 0, time.perf_counter()
    ncon = []
    while time.perf_counter() - t0 < args.seconds:
        mujoco.mj_step(scene.model, data)
        n += 1
        ncon.append(data.ncon)
    raw_sps = n / (time.perf_counter() - t0)
    print(f"physics: {raw_sps:,.0f} mj_step/s single thread (dt {scene.model.opt.timestep * 1e3:.3f} ms, "
          f"{np.mean(ncon):.1f} contacts avg)")  # fmt: skip

    scenes = [make_demo(args.task, s, scene_config(224))[0] for s in range(args.envs)]
    demos = [make_demo(args.task, s, scene_config(224))[1] for s in range(args.envs)]
    sim = BatchedSim(scenes)
    for s, d, dm in zip(scenes, sim.datas, demos):
        _held_state(s, dm, d, 0)
    fingers = np.stack([dm.joint_pos[0] + 0.1 for dm in demos])
    goal = (np.stack([dm.wrist_pos[0] for dm in demos]), np.stack([dm.wrist_quat[0] for dm in demos]))
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        sim.step(fingers, wrist_goal=goal)  # impedance wrist drive holding the grasp pose
        n += 1
    env_sps = n * args.envs / (time.perf_counter() - t0)
    substeps = scenes[0].config.physics_substeps
    print(f"env: {env_sps:,.0f} control steps/s for {args.envs} envs on {sim.num_threads} threads "
          f"(= {env_sps * substeps:,.0f} mj_step/s)")  # fmt: skip
    # Same work sequentially with raw mj_step calls only (no controls, no threads):
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < args.seconds:
        for s, d in zip(scenes, sim.datas):
            for _ in range(substeps):
                mujoco.mj_step(s.model, d)
        n += 1
    raw_ctrl_sps = n * args.envs / (time.perf_counter() - t0)
    print(f"ratio env control step / raw mj_step work (1 thread): {raw_ctrl_sps / env_sps * sim.num_threads:.2f} "
          f"(per-thread time of one env step ÷ time of its {substeps} raw mj_steps); "
          f"batch speed-up vs 1 thread raw: {env_sps / raw_ctrl_sps:.2f}×")  # fmt: skip
    sim.close()

    # The full tracking env (observations, 900-D targets, reward terms, metrics, resets) against the bare
    # batched physics of the very same scenes, threads and control, measured back to back in this run
    from dexfuture.control.target_sources import make_target_source
    from dexfuture.data.demos.generate import iter_demos
    from dexfuture.sim.entities import EntitySpec
    from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
    from dexfuture.spec.layout import ACTION_DIM

    def episodes_of(tasks):
        demos = iter_demos(tasks, 1 if len(tasks) > 1 else 8, render=False)
        return [EpisodeData(k, meta["task"], frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)
                for k, (frames, _, meta, _) in enumerate(demos)]  # fmt: skip

    for label, tasks in (("suite", registered_tasks()), (args.task, [args.task])):
        episodes = episodes_of(tasks)
        for mode in ("pose", "force"):
            env = TrackingEnv(episodes, EnvConfig(num_envs=args.envs, wrist_action=mode, random_start=True),
                              make_target_source("demo"))  # fmt: skip
            env.reset()
            zero = np.zeros((args.envs, ACTION_DIM))
            for _ in range(20):  # into mid-episode states
                env.step(zero)
            start = env.get_state()
            steps = args.steps
            # pass 1 (untimed): every physics state the env steps from, with the controls it applies
            recorded = []
            sim_step = env.sim.step
            env.sim.step = functools.partial(_recording_step, sim_step, recorded, env.sim)
            for _ in range(steps):
                env.step(zero)
            env.sim.step = sim_step
            # pass 2 (timed, --repeats times): the same episodes again from the start (the env resumes
            # bit-identically), in chunks of --chunk steps, each followed by the same control-step physics from
            # exactly the recorded states with BatchedSim.step alone (state writes untimed; the env's reset
            # settling is env work and not in it); then the env is put back where its chunk ended. Pairing each
            # chunk with its bare twin a moment later keeps the ratio honest on a machine whose speed drifts.
            env_s, bare_s, pair_ratio = [], [], []
            for _ in range(args.repeats):
                env.set_state(start)
                resets, t_env, t_bare = 0, 0.0, 0.0
                for c0 in range(0, steps, args.chunk):
                    chunk = recorded[c0 : c0 + args.chunk]
                    t0 = time.perf_counter()
                    for _ in chunk:
                        _, _, term, trunc, _ = env.step(zero)
                        resets += int(np.sum(term | trunc))
                    dt_env = time.perf_counter() - t0
                    resume = env.get_state()
                    dt_bare = 0.0
                    for scenes, states, fingers, wrist in chunk:
                        _restore(env.sim, scenes, states)
                        t0 = time.perf_counter()
                        sim_step(fingers, **wrist)
                        dt_bare += time.perf_counter() - t0
                    env.set_state(resume)
                    t_env, t_bare = t_env + dt_env, t_bare + dt_bare
                    pair_ratio.append(dt_env / dt_bare)
                env_s.append(t_env)
                bare_s.append(t_bare)
            tracking_sps = steps * args.envs / min(env_s)
            bare_sps = steps * args.envs / min(bare_s)
            q1, ratio, q3 = np.percentile(pair_ratio, [25, 50, 75])
            print(f"tracking env ({mode} wrist, {label}): {tracking_sps:,.0f} control steps/s for {args.envs} envs; "
                  f"bare batched physics of the same states {bare_sps:,.0f}/s on {env.sim.num_threads} threads "
                  f"(fastest of {args.repeats} runs each); ratio {ratio:.2f} (median of {len(pair_ratio)} "
                  f"{args.chunk}-step pairs, quartiles {q1:.2f}-{q3:.2f}; {resets} resets per run)"
                  )  # fmt: skip
            env.close()

    with EgoRenderer(scene.model) as r:
        r.render(data)
        t0 = time.perf_counter()
        k = 0
        while time.perf_counter() - t0 < args.seconds:
            r.render(data)
            k += 1
        print(f"render: {1000 * (time.perf_counter() - t0) / k:.2f} ms/frame at 224x224")

    tasks = registered_tasks()
    for render in (True, False):
        t0 = time.perf_counter()
        for i, name in enumerate(tasks):
            sc, dm = make_demo(name, 100 + i, scene_config(224))
            rr = EgoRenderer(sc.model) if render else None
            record_demo(sc, dm, renderer=rr)
            if rr:
                rr.close()
        rate = 60 * len(tasks) / (time.perf_counter() - t0)
        print(f"demos: {rate:.1f} demos/min {'with' if render else 'without'} RGB 224x224 (one of each task)")


def backend_table(task: str, backends: list[str], batch_sizes: list[int], seconds: float) -> None:
    """Env control steps/s per physics backend and batch size (see the module docstring), one line each."""
    from dexfuture.control.target_sources import make_target_source
    from dexfuture.data.demos.generate import iter_demos
    from dexfuture.sim.entities import EntitySpec
    from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
    from dexfuture.spec.layout import ACTION_DIM

    demos = iter_demos([task], 4, seed=0, render=False)
    episodes = [EpisodeData(k, meta["task"], frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)
                for k, (frames, _, meta, _) in enumerate(demos)]  # fmt: skip

    def rate(step, n_envs: int, sync=lambda: None) -> float:
        step()  # warm-up (Warp compiles its kernels on the first step, cached on disk afterwards)
        sync()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or n < 3:
            step()
            n += 1
        sync()
        return n * n_envs / (time.perf_counter() - t0)

    print(f"backends ({task}, env control steps/s = 4 physics steps each; batched physics holding the demos' "
          f"frame-0 grasps, tracking env on demo targets with zero residual):")
    for backend in backends:
        for n_envs in batch_sizes:
            try:
                cfg = EnvConfig(num_envs=n_envs, backend=backend, one_structure_per_task=True)
                env = TrackingEnv(episodes, cfg, make_target_source("demo"))
            except ImportError as e:
                print(f"  {backend:7s} {n_envs:5d} envs: not available ({e})")
                break
            env.reset(np.arange(n_envs) % len(episodes))
            sim = env.sim
            fingers = env.actions.joint_targets.copy()
            q = env.state.wrist_qpos()  # hold the palms where they are (goal quaternion xyzw)
            goal = (q[..., :3].copy(), np.roll(q[..., 3:], -1, axis=-1))
            physics = rate(functools.partial(sim.step, fingers, wrist_goal=goal), n_envs)
            tracking = rate(functools.partial(env.step, np.zeros((n_envs, ACTION_DIM))), n_envs)
            line = (f"  {backend:7s} {n_envs:5d} envs: batched physics {physics:9,.0f}/s  "
                    f"tracking env {tracking:9,.0f}/s")  # fmt: skip
            if backend == "mjwarp":
                import warp as wp

                (st,) = [s for s in sim._structures.values() if s.active.any()]
                device = rate(functools.partial(st.step, sim.substeps), n_envs, wp.synchronize)
                line += f"  device stepping alone {device:9,.0f}/s on {sim.device}"
            else:
                line += f"  ({sim.num_threads} threads)"
            print(line, flush=True)
            env.close()


def device_table(task: str, batch_sizes: list[int], seconds: float) -> None:
    """MuJoCo Warp: control steps/s of the device stepping alone (the held controls uploaded each step, nothing
    copied back), every world in one demo's settled frame-0 state: batch sizes beyond what the env's host
    mirrors hold in memory (an MjData reserves ~18 MB)."""
    import warp as wp

    from dexfuture.control.target_sources import make_target_source
    from dexfuture.data.demos.generate import iter_demos
    from dexfuture.sim.entities import EntitySpec
    from dexfuture.sim.env import EnvConfig, EpisodeData, TrackingEnv
    from dexfuture.sim.mjwarp import _Structure

    frames, _, meta, _ = next(iter(iter_demos([task], 1, seed=0, render=False)))
    episode = EpisodeData(0, task, frames, [EntitySpec.from_json(e) for e in meta["entities"]], meta)
    env = TrackingEnv([episode], EnvConfig(num_envs=1), make_target_source("demo"))
    env.reset()
    scene, data = env.sim.scenes[0], env.sim.datas[0]
    for n in batch_sizes:
        st = _Structure(scene.model, n, _device(), 160, 768)
        for w in range(n):
            st.set_world_model(w, scene.model)
        st.push(list(range(n)), [data] * n)
        st.step(scene.config.physics_substeps)  # warm-up / compile
        wp.synchronize()
        k, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds or k < 3:
            st.step(scene.config.physics_substeps)
            k += 1
        wp.synchronize()
        rate = k * n / (time.perf_counter() - t0)
        print(f"  mjwarp {n:6d} worlds: device stepping alone {rate:12,.0f} control steps/s on {_device()}", flush=True)
    env.close()


def _device() -> str:
    from dexfuture.sim.mjwarp import default_device, import_warp

    return default_device(import_warp()[0])


if __name__ == "__main__":
    main()
