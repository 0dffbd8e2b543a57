"""The map build on a real local Ray instance: the Ray and local executors build the same map, and a task whose
worker process is killed is retried and the map is still complete (mapping/executor.py, mapping/build_tasks.py).

Ray runs on loopback only, without the dashboard, with its session files under this module's pytest temp folder,
and is shut down at the end."""

import functools
import os
import signal
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from hi2gsloc_ros.map.store import MapStore
from hi2gsloc_ros.mapping.build_map import BuildConfig, build_map
from hi2gsloc_ros.mapping.build_tasks import fit_cell_task
from hi2gsloc_ros.mapping.executor import ExecutorError, LocalExecutor, RayExecutor, create_executor
from hi2gsloc_ros.synthetic.scene import SceneConfig, generate_scene

# Loopback only: Ray otherwise binds its services to the machine's address; read when ray is first imported.
os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
ray = pytest.importorskip("ray", reason="ray is an optional extra ([ray]); it is in requirements-dev.txt")

torch.set_num_threads(1)  # 2 threads on this oversubscribed box spin-wait: 10x slower
SCENE = SceneConfig(seed=1, area=50.0, altitude=30.0, width=128, height=96, num_train=4, num_query=1, spacing=0.85,
                    prior_noise_m=None, num_points3d=150, supersample=1, texture_resolution=0.4,
                    terrain_resolution=0.5, progress=False)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth") / "scene"
    generate_scene(SCENE, root)
    return root


@pytest.fixture(scope="module")
def ray_instance(tmp_path_factory):
    # Session files under a short pytest folder (Ray's unix sockets live there; their paths must stay under ~107
    # characters).
    temp = tmp_path_factory.mktemp("ray")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=str(temp), log_to_driver=False)
    assert ray.util.get_node_ip_address() == "127.0.0.1"
    # This module's helpers go to the workers by value (the test folder is not importable there).
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


def config(scene: Path, out: Path) -> BuildConfig:
    return BuildConfig(gaussians=scene / "scene.ply", colmap=scene / "sparse" / "0", images=scene / "images", out=out,
                       fine_long_edge=128, num_landmarks=200, detector_iterations=5, partition_grid=(2, 1),
                       detector={"crop": 32}, eval_views=0, progress=False,
                       # The torch rasterizer: numba's would be compiled again in every new Ray worker process.
                       render_backend="cpu")


def _die_on_first_attempt(fn, marker: str, task):
    """In a Ray worker: the first attempt of cell 0's task kills its own worker process (as the OOM killer or a
    lost node would); the retry finds the marker and runs the task."""
    if task.cell == 0 and not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)
    return fn(task)


class KillingRayExecutor(RayExecutor):
    """The real RayExecutor; its fitting tasks run through _die_on_first_attempt."""

    def __init__(self, marker: Path, **kw) -> None:
        super().__init__(**kw)
        self.marker = str(marker)

    def map(self, fn, items, **kw):
        if fn is fit_cell_task:
            fn = functools.partial(_die_on_first_attempt, fn, self.marker)
        return super().map(fn, items, **kw)


def _cells(out: Path):
    store = MapStore(out)
    return store, [store.load_cell(c) for c in store.cell_ids]


def test_ray_and_local_executors_build_the_same_map_and_a_killed_task_is_retried(scene, tmp_path, ray_instance):
    # One Ray build, in which the worker running cell 0's fitting task is killed on its first attempt: the task
    # is retried, and the map is complete and the same as the local executor's (Ray builds cost ~1 min here).
    local_out, ray_out = tmp_path / "local", tmp_path / "ray"
    with LocalExecutor() as ex:
        build_map(config(scene, local_out), executor=ex)
    marker = tmp_path / "killed_once"
    with KillingRayExecutor(marker, max_retries=2, cpus_per_task=1) as ex:
        assert ex.info()["cluster_cpus"] == 2
        report = build_map(config(scene, ray_out), executor=ex)
    assert marker.is_file() and int(marker.read_text()) != os.getpid()  # it was a worker that died
    assert report.timings_s["fit_cells"] > 0
    store_l, cells_l = _cells(local_out)
    store_r, cells_r = _cells(ray_out)
    assert store_r.manifest["built_by"]["executor"]["name"] == "ray"
    assert store_l.manifest["built_by"]["executor"]["name"] == "local"
    assert store_l.cell_ids == store_r.cell_ids and len(store_l.cell_ids) == 2
    for a, b in zip(cells_l, cells_r):
        assert len(a) == len(b) > 0
        np.testing.assert_array_equal(a.means, b.means)
        # float16 storage: the same solve in another process may differ in the last bit of float32, which can
        # flip a float16 rounding; one float16 step (~1e-3 relative) is the tolerance.
        np.testing.assert_allclose(a.features.astype(np.float32), b.features.astype(np.float32), rtol=2e-3,
                                   atol=2e-3)
    lm_l, lm_r = store_l.landmarks(), store_r.landmarks()
    assert len(lm_l) == len(lm_r) == 200
    assert np.mean(lm_l.gaussian_ids * 10 + lm_l.cell_ids == lm_r.gaussian_ids * 10 + lm_r.cell_ids) > 0.95
    assert store_r.manifest["extra"]["training_images"] == store_l.manifest["extra"]["training_images"]

    # Without retries the same kill fails the build with the task named, and no map appears.
    marker.unlink()
    with KillingRayExecutor(marker, max_retries=0) as ex, pytest.raises(ExecutorError, match="fit cells: task 0"):
        build_map(config(scene, tmp_path / "lost"), executor=ex)
    assert not (tmp_path / "lost").exists()
    assert not (tmp_path / ".lost.build").exists()  # the tasks' files are removed too


def test_executor_errors_name_the_problem():
    with pytest.raises(ExecutorError, match="must be one of"):
        create_executor("dask")
    with pytest.raises(ExecutorError, match="workers >= 1"):
        LocalExecutor(0)
    assert LocalExecutor(1).map(abs, [-1, 2, -3], desc="abs", progress=False) == [1, 2, 3]
