"""`interaction_node`: camera topics and query points in; masks, affordance, depth, overlay,
markers and interaction proposals out, each stamped with the header of the image it answers.

A managed (lifecycle) node: configure loads the model, activate subscribes, deactivate
unsubscribes, cleanup frees the model. With `autostart` (the default) it configures and activates
itself at start-up, so `ros2 run` behaves like a plain node; a checkpoint that cannot be loaded
then ends the process at once with a one-line reason and exit status 1.
"""

from __future__ import annotations

import gc
import sys
import threading
import time
import traceback
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PointStamped, PolygonStamped
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from msg_adapters import camera_info, diagnostics, evaluation, image, interactions, markers, queries
from msg_adapters.messages import stamp_key
from threedoi_ros.inference.frame import FrameAnswer, answer_frame, intrinsics_fit
from threedoi_ros.geometry import Intrinsics, LiftSettings
from threedoi_ros.render.overlay import draw_overlay, heat_overlay
from threedoi_ros.inference.predictor import Predictor

from . import parameters
from .frames import Frame, PendingQueries, PendingQuery, StampCache
from .stats import NodeStats
from .worker import InferenceWorker, Job

THROTTLE_S = 2.0  # the same warning at most this often


class InteractionNode(LifecycleNode):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("interaction_node", **kwargs)
        parameters.declare(self)
        self.settings: parameters.Settings | None = None
        self.predictor: Predictor | None = None
        self.worker: InferenceWorker | None = None
        self.stats = NodeStats()
        self._lock = threading.Lock()  # guards the state below, shared with the worker thread
        self._frames: StampCache[Frame] = StampCache(1)
        self._depths: StampCache[np.ndarray] = StampCache(1)
        self._pending = PendingQueries(1)
        self._camera_infos: StampCache[Intrinsics] = StampCache(1)
        self._camera_info_arrived = threading.Condition(self._lock)
        self._releasing = False  # set while the worker is being stopped: no frame waits any longer
        self._active: np.ndarray | None = None  # tracking mode: the query set answered on every frame
        self._encoded_serial: int | None = None  # the frame the predictor holds an embedding of (worker thread only)
        self._outputs: dict[str, Any] = {}
        self._inputs: list[Any] = []
        self._housekeeping: list[Any] = []
        self.configure_error: str | None = None
        self._warned: dict[str, float] = {}

    # ------------------------------------------------------------------ lifecycle

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.settings = parameters.read(self)
            s = self.settings
            self.predictor = Predictor.open(str(s["checkpoint"]), device=s["device"], precision=s["precision"], threads=int(s["threads"]) or None)
        except (ValueError, OSError) as exc:
            self.configure_error = " ".join(str(exc).split())
            self.get_logger().error(f"cannot configure: {self.configure_error}")
            self.predictor = None
            return TransitionCallbackReturn.FAILURE
        self._frames = StampCache(int(s["frame_cache"]))
        self._depths = StampCache(int(s["frame_cache"]))
        self._camera_infos = StampCache(int(s["frame_cache"]))
        self._pending = PendingQueries(int(s["pending_queries"]))
        qos = s.output_qos()
        kinds = {
            "masks": (Image, "~/masks"), "affordance": (Image, "~/affordance"), "affordance_color": (Image, "~/affordance/color"),
            "depth": (Image, "~/depth"), "overlay": (Image, "~/overlay"), "markers": (MarkerArray, "~/markers"),
            "interactions": (String, "~/interactions"), "evaluation": (String, "~/evaluation"),
        }
        self._outputs = {k: self.create_lifecycle_publisher(t, topic, qos) for k, (t, topic) in kinds.items() if s.publishes(k)}
        self._outputs["diagnostics"] = self.create_lifecycle_publisher(DiagnosticArray, "/diagnostics", 10)
        self.worker = InferenceWorker(self._process, self._on_job_error, int(s["pending_queries"]))
        self.get_logger().info(f"model loaded from {s['checkpoint']}: {self.predictor.describe()}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        s = self.settings
        image_qos = s.image_qos()
        if s["image_transport"] == "compressed":
            self._inputs.append(self.create_subscription(CompressedImage, "image/compressed", self._on_compressed, image_qos))
        else:
            self._inputs.append(self.create_subscription(Image, "image", self._on_image, image_qos))
        self._inputs += [
            self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, image_qos),
            self.create_subscription(Image, "depth", self._on_depth, image_qos),
            self.create_subscription(Point, "query_point", self._on_point, s.query_qos()),
            self.create_subscription(PointStamped, "query_point_stamped", self._on_point_stamped, s.query_qos()),
            self.create_subscription(PolygonStamped, "query_points", self._on_points, s.query_qos()),
        ]
        self._housekeeping = [self.create_timer(0.05, self._expire_queries), self.create_timer(float(s["diagnostics_period"]), self._report)]
        self.get_logger().info(f"active: {'compressed ' if s['image_transport'] == 'compressed' else ''}images with {s['image_reliability']} QoS; tracking {'on' if self._live('tracking') else 'off'}")
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        for sub in self._inputs:
            self.destroy_subscription(sub)
        for timer in self._housekeeping:
            self.destroy_timer(timer)
        self._inputs, self._housekeeping = [], []
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._inputs:
            self.on_deactivate(state)
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        if self.worker is not None:
            with self._camera_info_arrived:
                self._releasing = True
                self._camera_info_arrived.notify_all()
            self.worker.stop()
            with self._lock:
                self._releasing = False
        for pub in self._outputs.values():
            self.destroy_lifecycle_publisher(pub)
        self._outputs, self.worker, self.predictor = {}, None, None
        self._encoded_serial = None
        with self._lock:
            self._active = None
        gc.collect()

    # ------------------------------------------------------------------ inputs

    def _live(self, name: str) -> Any:
        """A parameter that may change while the node runs."""
        return self.get_parameter(name).value

    def _warn(self, what: str, exc: BaseException) -> None:
        """Log a skipped input; the same reason is repeated at most every THROTTLE_S seconds, so a
        camera streaming bad frames does not flood the log while each new problem still shows."""
        self.stats.count("bad_messages")
        text = f"{what}: {exc}; skipped"
        now = time.monotonic()
        with self._lock:
            if now - self._warned.get(text, -THROTTLE_S) < THROTTLE_S:
                return
            if len(self._warned) > 256:  # reasons naming stamps are all distinct: forget old ones
                self._warned = {k: t for k, t in self._warned.items() if now - t < THROTTLE_S}
            self._warned[text] = now
        self.get_logger().warning(text)

    def _on_image(self, msg: Image) -> None:
        self._on_frame(msg, image.image_to_rgb, "image")

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._on_frame(msg, image.compressed_to_rgb, "image/compressed")

    def _on_frame(self, msg: Any, decode: Any, topic: str) -> None:
        self.stats.count("frames_in")
        try:
            rgb = decode(msg)
        except ValueError as exc:
            self._warn(f"{topic} message", exc)
            return
        frame = Frame(header=msg.header, rgb=rgb, stamp=stamp_key(msg.header.stamp))
        tolerance = float(self._live("stamp_tolerance"))
        with self._lock:
            self._frames.add(frame.stamp, frame)
            waiting = self._pending.take_matching(frame.stamp, tolerance)
            active = self._active if self._live("tracking") else None
        for query in waiting:
            self._submit(frame, query.points, tracking=False, received=query.received)
        if active is not None:
            self._submit(frame, active, tracking=True, received=frame.received)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        self.stats.count("camera_info_in")
        try:
            intrinsics = camera_info.camera_info_to_intrinsics(msg)
        except ValueError as exc:
            self._warn("camera_info message", exc)
            return
        with self._camera_info_arrived:
            self._camera_infos.add(stamp_key(msg.header.stamp), intrinsics)
            self._camera_info_arrived.notify_all()

    def _on_depth(self, msg: Image) -> None:
        self.stats.count("depth_in")
        try:
            depth = image.depth_to_array(msg)
        except ValueError as exc:
            self._warn("depth message", exc)
            return
        with self._lock:
            self._depths.add(stamp_key(msg.header.stamp), depth)

    def _on_point(self, msg: Point) -> None:
        self._on_query(msg, queries.from_point, "query_point")

    def _on_point_stamped(self, msg: PointStamped) -> None:
        self._on_query(msg, queries.from_point_stamped, "query_point_stamped")

    def _on_points(self, msg: PolygonStamped) -> None:
        self._on_query(msg, queries.from_polygon_stamped, "query_points")

    def _on_query(self, msg: Any, parse: Any, topic: str) -> None:
        self.stats.count("queries_in")
        received = time.monotonic()
        try:
            query = parse(msg)
        except ValueError as exc:
            self._warn(f"{topic} message", exc)
            return
        tolerance = float(self._live("stamp_tolerance"))
        with self._lock:
            if self._live("tracking"):
                self._active = query.points
            frame = self._frames.latest() if query.stamp is None else self._frames.find(query.stamp, tolerance)
            if frame is None and query.stamp is not None:
                dropped = self._pending.add(PendingQuery(query.points, query.stamp, received + float(self._live("query_timeout")), received))
                if dropped is not None:
                    self._warn(topic, ValueError(f"too many queries waiting for their images; dropped the one for stamp {dropped.stamp}"))
                return
        if frame is None:
            self._warn(topic, ValueError("no image has been received yet"))
            return
        self._submit(frame, query.points, tracking=False, received=received)

    def _expire_queries(self) -> None:
        with self._lock:
            expired = self._pending.take_expired(time.monotonic())
        for q in expired:
            self._warn("query", ValueError(f"no image with stamp {q.stamp[0]}.{q.stamp[1]:09d} arrived within {self._live('query_timeout')} s"))

    def _submit(self, frame: Frame, points: np.ndarray, tracking: bool, received: float) -> None:
        if self.worker is not None:
            self.worker.submit(Job(frame=frame, points=points, tracking=tracking, received=received))

    # ------------------------------------------------------------------ inference (worker thread)

    def _process(self, job: Job) -> None:
        predictor = self.predictor
        if predictor is None:
            return
        tolerance = float(self._live("stamp_tolerance"))
        with self._lock:
            depth = self._depths.find(job.frame.stamp, tolerance)
        intrinsics = self._camera_info_for(job.frame, tolerance)
        if self._encoded_serial != job.frame.serial:  # a click on an encoded image reuses its embedding
            self._encoded_serial = None
            predictor.set_image(job.frame.rgb)
            self._encoded_serial = job.frame.serial
            self.stats.count("images_encoded")
        settings = LiftSettings(
            steps=int(self._live("motion.steps")),
            max_rotation_rad=float(self._live("motion.max_rotation")),
            max_translation_m=float(self._live("motion.max_translation")),
        )
        try:
            answer = answer_frame(predictor, job.frame.rgb, job.points, intrinsics, depth, settings, encode=False)
        except ValueError as exc:
            self._warn("query", exc)
            return
        self._publish(answer, job, predictor)
        latency = time.monotonic() - job.received
        self.stats.record_latency(latency)
        self.stats.count("frames_processed" if job.tracking else "queries_answered")

    def _camera_info_for(self, frame: Frame, tolerance: float) -> Intrinsics | None:
        """The camera info with the frame's stamp, else the latest one (a camera whose infos are
        not stamped like its images).

        Camera info and image come on separate topics, in either order. If the latest info is
        for another image size (a bag whose image size changes between frames), the frame's own
        may still be on its way: wait for it, up to `query_timeout`, rather than skip the frame.
        """
        height, width = frame.rgb.shape[:2]
        deadline = time.monotonic() + float(self._live("query_timeout"))
        with self._camera_info_arrived:
            while True:
                own = self._camera_infos.find(frame.stamp, tolerance)
                latest = self._camera_infos.latest()
                left = deadline - time.monotonic()
                if own is not None or latest is None or intrinsics_fit(latest, width, height) or left <= 0 or self._releasing:
                    return own if own is not None else latest
                self._camera_info_arrived.wait(left)

    def _on_job_error(self, job: Job, exc: BaseException) -> None:
        if not self.context.ok():
            return  # shutting down (Ctrl-C): the publishers are gone, nothing went wrong
        self.get_logger().error(f"inference failed on frame {job.frame.stamp}: {exc!r}\n{traceback.format_exc()}")

    def _publish(self, answer: FrameAnswer, job: Job, predictor: Predictor) -> None:
        header, rgb, pubs = job.frame.header, job.frame.rgb, self._outputs
        if "masks" in pubs:
            pubs["masks"].publish(image.array_to_image(answer.labels, "mono8", header, Image))
        if "affordance" in pubs:
            pubs["affordance"].publish(image.array_to_image(answer.affordance, "32FC1", header, Image))
        if "affordance_color" in pubs:
            pubs["affordance_color"].publish(image.array_to_image(heat_overlay(rgb, answer.affordance), "bgr8", header, Image))
        if "depth" in pubs:
            pubs["depth"].publish(image.array_to_image(answer.depth.metres, "32FC1", header, Image))
        if "overlay" in pubs:
            pubs["overlay"].publish(image.array_to_image(draw_overlay(rgb, answer.results, heat=answer.affordance, labels=answer.labels), "bgr8", header, Image))
        if "markers" in pubs:
            pubs["markers"].publish(markers.answer_to_markers(answer, header, float(self._live("marker_lifetime"))))
        if "evaluation" in pubs:
            pubs["evaluation"].publish(String(data=evaluation.evaluation_json(answer, predictor.depth, header)))
        if "interactions" in pubs:
            model = {"device": str(predictor.device), "precision": predictor.precision}
            text = interactions.interactions_json(answer, header, model, latency_s=time.monotonic() - job.received)
            pubs["interactions"].publish(String(data=text))

    # ------------------------------------------------------------------ diagnostics

    def _report(self) -> None:
        worker, predictor = self.worker, self.predictor
        if worker is None or predictor is None:
            return
        p50, p95 = self.stats.latency_percentiles()
        s, c = self.stats, worker.counters
        values = {
            "frames in": s.frames_in, "depth images in": s.depth_in, "camera infos in": s.camera_info_in,
            "frames processed": s.frames_processed, "frames dropped": c.frames_dropped, "images encoded": s.images_encoded,
            "queries in": s.queries_in, "queries answered": s.queries_answered, "queries dropped": c.queries_dropped,
            "bad messages": s.bad_messages, "failed jobs": c.jobs_failed, "waiting": worker.pending(), "queries waiting for images": len(self._pending),
            "latency p50 s": "n/a" if p50 is None else f"{p50:.3f}", "latency p95 s": "n/a" if p95 is None else f"{p95:.3f}",
            "device": str(predictor.device), "precision": predictor.precision,
        }
        ok = c.jobs_failed == 0
        self._outputs["diagnostics"].publish(
            diagnostics.status_array(self.get_clock().now().to_msg(), f"{self.get_name()}: 3DOI inference", predictor.describe(), ok, "running", values)
        )
        self.get_logger().info(", ".join(f"{k} {v}" for k, v in values.items()))


def main(args: list[str] | None = None) -> int:
    rclpy.init(args=args)
    node = InteractionNode()
    try:
        if node.get_parameter("autostart").value:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                print(f"interaction_node: {node.configure_error or 'configuration failed'}", file=sys.stderr)
                return 1
            node.trigger_activate()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node.worker is not None:
            node.worker.stop()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
