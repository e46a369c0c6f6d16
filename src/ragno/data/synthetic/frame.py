"""``simulate_frame``, the simulator's single entry point (its records are in ``records``).

Everything is NumPy (float64 geometry, float32 points) in the LiDAR / ego frame with the LiDAR at
the origin: x forward, y left, z up, metres; the ground lies near ``z = -mount_height``. A frame is
a pure function of ``(config, index)``: its random generators are seeded from ``config.seed`` and
``index`` only (``frame_rng``), so any frame can be regenerated alone and frames can be made in
any order; the scene's stream does not depend on the sensors, so one seed gives the same street
for every LiDAR and camera setup.

Pipeline: ``scene.make_scene`` (primitives + objects) -> ``lidar.scan`` (rotating LiDAR) and
``camera.render`` (one pinhole image per camera) with the same ray caster (``raycast``), so image
and LiDAR agree on occlusion by construction -> ``labels.make_labels`` (per camera).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from ragno.data.synthetic.camera import make_cameras, render
from ragno.data.synthetic.labels import make_labels
from ragno.data.synthetic.lidar import make_sensor, scan
from ragno.data.synthetic.records import CameraView, SimConfig, SimFrame
from ragno.data.synthetic.scene import make_scene
from ragno.errors import ConfigError

#: Independent random streams of a frame: the scene does not depend on the sensors, so one seed
#: gives the same street seen by an HDL-64, an HDL-32 or a VLP-16.
STREAMS = ("scene", "lidar", "camera")


def frame_rng(seed: int, index: int, stream: str = "scene") -> np.random.Generator:
    """The random generator of one stream of frame ``index`` (independent of every other frame and stream)."""
    if index < 0:
        raise ConfigError(f"synthetic frame index must be >= 0, got {index}")
    key = STREAMS.index(stream)
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(index), 0x52A6, key]))


def tone(view: CameraView, config: SimConfig) -> CameraView:
    """The view with ``config.image_brightness`` and ``image_saturation`` applied to its image (unchanged at 1, 1):
    each pixel moves away from its grey (channel mean) by the saturation, then scales by the brightness."""
    if config.image_brightness == 1.0 and config.image_saturation == 1.0:
        return view
    rgb = view.image.astype(np.float32)
    grey = rgb.mean(axis=2, keepdims=True)
    out = (grey + float(config.image_saturation) * (rgb - grey)) * float(config.image_brightness)
    return dataclasses.replace(view, image=np.clip(out + 0.5, 0, 255).astype(np.uint8))


def simulate_frame(config: SimConfig, index: int, timings: dict[str, float] | None = None) -> SimFrame:
    """Simulate frame ``index``: scene, LiDAR scan, camera images and labels.

    Deterministic from ``(config.seed, index)`` (and the rest of ``config``).

    Args:
        timings: when given, CPU seconds spent per stage are added to it ("scene", "lidar", "cameras", "labels").
    """
    clock = [time.process_time()]

    def lap(stage: str) -> None:
        now = time.process_time()
        if timings is not None:
            timings[stage] = timings.get(stage, 0.0) + now - clock[0]
        clock[0] = now

    sensor = make_sensor(config)
    scene = make_scene(config, sensor, frame_rng(config.seed, index, "scene"))
    lap("scene")
    lidar = scan(scene, sensor, frame_rng(config.seed, index, "lidar"), config.object_return, config.intensity_scale)
    lap("lidar")
    camera_rng = frame_rng(config.seed, index, "camera")
    views = tuple(tone(render(scene, cam, camera_rng), config) for cam in make_cameras(config))
    lap("cameras")
    object_points = np.bincount(lidar.point_instance[lidar.point_instance >= 0], minlength=len(scene.objects))
    labels = tuple(make_labels(scene, view, object_points) for view in views)
    lap("labels")
    return SimFrame(
        seed=config.seed,
        index=index,
        points=lidar.points,
        ring=lidar.ring,
        point_instance=lidar.point_instance,
        sensor=sensor,
        objects=scene.objects,
        views=views,
        labels=labels,
        point_material=lidar.material,
        object_points=object_points,
    )
