"""`interaction_node`: camera topics and query points in; typed interactions, masks, affordance,
depth, overlay and markers out, each stamped with the header of the image it answers; and the
`~/query` service, which answers one image and its points for the caller alone.

A managed (lifecycle) node: configure loads the model, activate subscribes and offers the service,
deactivate withdraws both, cleanup frees the model. With `autostart` (the default) it configures
and activates itself at start-up, so `ros2 run` behaves like a plain node; a checkpoint that cannot
be loaded then ends the process at once with a one-line reason and exit status 1.

Outputs are computed only for listeners: each is drawn, converted and published only while it has
a subscriber, and a frame nobody listens to is not encoded at all.

Threads and locks. The executor runs the topic callbacks and timers in the node's default
(mutually exclusive) group and the service in its own group, so a request waiting for inference
never holds up the topics. Inference runs on the worker thread. `_lock` guards the caches shared
with the worker; `_warn_lock` only the warning throttle. Both are leaf locks: nothing is logged,
published, submitted or waited for while one is held (the worker's own lock is a leaf too). The
only wait on `_lock`'s condition is the worker's for a frame's camera info, which `_stop_worker`
ends at once. On SIGINT or SIGTERM the process exits within about a second whatever the worker is
doing: an inference still running is abandoned (see `main`).
"""

from __future__ import annotations

import gc
import os
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point, PointStamped, PolygonStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import String
from visualization_msgs.msg import MarkerArray

from msg_adapters import camera_info, diagnostics, evaluation, image, interaction_msgs, interactions, markers, queries
from msg_adapters.messages import stamp_key
from threedoi_msgs.msg import InteractionArray
from threedoi_msgs.srv import QueryInteractions
from threedoi_ros.geometry import Intrinsics, LiftSettings, metric_depth
from threedoi_ros.inference.frame import FrameAnswer, answer_frame, intrinsics_fit
from threedoi_ros.inference.predictor import Predictor
from threedoi_ros.inference.preprocess import DEFAULT_LIMITS, InputLimits
from threedoi_ros.render.overlay import draw_overlay, heat_overlay

from . import fastdds_profile, parameters
from .frames import Frame, PendingQueries, PendingQuery, StampCache
from .stats import NodeStats
from .worker import InferenceWorker, Job

DEPENDENT_OUTPUTS = {"depth": ("depth_camera_info",)}  # published with an output, switched with it
THROTTLE_S = 2.0  # the same warning at most this often
SHUTDOWN_WAIT_S = 1.0  # how long a signalled process waits for the inference in progress
WAIT_SLICE_S = 0.1  # a service call rechecks shutdown this often while it waits for its answer
EXPIRY_CHECK_S = 0.05  # how often waiting stamped queries are checked for their timeout

# Output name (parameters.OUTPUTS, plus the camera info that goes with ~/depth/image) -> message type.
OUTPUT_TYPES: dict[str, type] = {
    "masks": Image,
    "affordance": Image,
    "affordance_color": Image,
    "depth": Image,
    "depth_camera_info": CameraInfo,
    "depth_relative": Image,
    "overlay": Image,
    "overlay_compressed": CompressedImage,
    "markers": MarkerArray,
    "interactions": InteractionArray,
    "interactions_json": String,
    "evaluation": String,
}


@dataclass
class Reply:
    """A service call waiting for its answer: the worker fills `response` and sets `done`."""

    query: interaction_msgs.ServiceQuery
    done: threading.Event = field(default_factory=threading.Event)
    response: Any = None
    failure: str | None = None

    def fail(self, reason: str) -> None:
        self.failure = " ".join(reason.split())
        self.done.set()


class InteractionNode(LifecycleNode):
    def __init__(self, **kwargs: Any) -> None:
        super().__init__("interaction_node", **kwargs)
        parameters.declare(self)
        self.settings: parameters.Settings | None = None
        self.predictor: Predictor | None = None
        self.limits = DEFAULT_LIMITS  # max_queries, max_image_pixels: what one message may ask
        self.worker: InferenceWorker | None = None
        self.stats = NodeStats()
        self._lock = threading.Lock()  # guards the caches below, shared with the worker thread (a leaf lock)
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
        self._service: Any = None
        self._service_group = MutuallyExclusiveCallbackGroup()  # one request at a time, beside the topics
        self._housekeeping: list[Any] = []
        self._expiry: Any = None  # the timer that expires waiting queries (running only while some wait)
        self.configure_error: str | None = None
        self._warn_lock = threading.Lock()  # guards _warned only (a leaf lock)
        self._warned: dict[str, float] = {}
        self.middleware = "as the environment sets it"  # main() says which Fast DDS profile it chose

    # ------------------------------------------------------------------ lifecycle

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.settings = parameters.read(self)
            s = self.settings
            self.limits = InputLimits(max_pixels=int(s["max_image_pixels"]), max_queries=int(s["max_queries"]))
            self.predictor = Predictor.open(
                str(s["checkpoint"]), device=s["device"], precision=s["precision"], threads=int(s["threads"]) or None
            )
            self.predictor.limits = self.limits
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
        # ~/depth/camera_info beside ~/depth/image; ~/evaluation (last in OUTPUTS) created last, since
        # the bag harness starts recording once it discovers that one
        names = [m for n in parameters.OUTPUTS if s.publishes(n) for m in (n, *DEPENDENT_OUTPUTS.get(n, ()))]
        self._outputs = {
            n: self.create_lifecycle_publisher(OUTPUT_TYPES[n], parameters.output_topic(n), qos) for n in names
        }
        self._outputs["diagnostics"] = self.create_lifecycle_publisher(DiagnosticArray, "/diagnostics", 10)
        self.worker = InferenceWorker(
            self._process, self._on_job_error, int(s["pending_queries"]), self._on_job_dropped
        )
        self.get_logger().info(f"model loaded from {s['checkpoint']}: {self.predictor.describe()}")
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        s = self.settings
        image_qos = s.image_qos()
        if s["image_transport"] == "compressed":
            self._inputs.append(
                self.create_subscription(CompressedImage, "image/compressed", self._on_compressed, image_qos)
            )
        else:
            self._inputs.append(self.create_subscription(Image, "image", self._on_image, image_qos))
        self._inputs += [
            self.create_subscription(CameraInfo, "camera_info", self._on_camera_info, image_qos),
            self.create_subscription(Image, "depth", self._on_depth, image_qos),
            self.create_subscription(Point, "query_point", self._on_point, s.query_qos()),
            self.create_subscription(PointStamped, "query_point_stamped", self._on_point_stamped, s.query_qos()),
            self.create_subscription(PolygonStamped, "query_points", self._on_points, s.query_qos()),
        ]
        self._service = self.create_service(
            QueryInteractions, "~/query", self._on_request, callback_group=self._service_group
        )
        # The expiry timer runs only while stamped queries wait for their images: an executor
        # woken 20 times a second costs an idle node 7 % of a core, taken from inference.
        self._expiry = self.create_timer(EXPIRY_CHECK_S, self._expire_queries)
        self._expiry.cancel()
        self._housekeeping = [self._expiry, self.create_timer(float(s["diagnostics_period"]), self._report)]
        self.get_logger().info(
            f"active: {'compressed ' if s['image_transport'] == 'compressed' else ''}images with "
            f"{s['image_reliability']} QoS; "
            f"tracking {'on' if self._live('tracking') else 'off'}; service {self._service.srv_name}"
        )
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        for sub in self._inputs:
            self.destroy_subscription(sub)
        for timer in self._housekeeping:
            self.destroy_timer(timer)
        if self._service is not None:
            self.destroy_service(self._service)
        self._inputs, self._housekeeping, self._service, self._expiry = [], [], None, None
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self._inputs:
            self.on_deactivate(state)
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def stop_worker(self, timeout: float, while_running: bool = False) -> bool:
        """End the worker: no frame waits for its camera info any longer, waiting jobs are dropped
        (a waiting service call is answered with a failure), and the job in progress is waited for
        up to `timeout` seconds; with `while_running`, no longer than the context is ok (a signal
        ends the wait of a lifecycle cleanup at once). True if the worker has ended."""
        worker = self.worker
        if worker is None:
            return True
        with self._camera_info_arrived:
            self._releasing = True
            self._camera_info_arrived.notify_all()
        ended = worker.stop(timeout, keep_waiting=self.context.ok if while_running else (lambda: True))
        with self._lock:
            self._releasing = False
        return ended

    def _release(self) -> None:
        self.stop_worker(timeout=30.0, while_running=True)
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

    def _warn(self, what: str, exc: BaseException | str) -> None:
        """Log a skipped input; the same reason is repeated at most every THROTTLE_S seconds, so a
        camera streaming bad frames does not flood the log while each new problem still shows.
        Takes only `_warn_lock`: callable from any thread, with or without `_lock` held."""
        self.stats.count("bad_messages")
        self._log_throttled(f"{what}: {exc}; skipped")

    def _log_throttled(self, text: str) -> None:
        now = time.monotonic()
        with self._warn_lock:
            if now - self._warned.get(text, -THROTTLE_S) < THROTTLE_S:
                return
            if len(self._warned) > 256:  # reasons naming stamps are all distinct: forget old ones
                self._warned = {k: t for k, t in self._warned.items() if now - t < THROTTLE_S}
            self._warned[text] = now
        self.get_logger().warning(text)

    def _listeners(self) -> set[str]:
        """The outputs that have a subscriber now (what an answer computes and publishes)."""
        return {
            name for name, pub in self._outputs.items() if name != "diagnostics" and pub.get_subscription_count() > 0
        }

    def _on_image(self, msg: Image) -> None:
        self._on_frame(msg, lambda m: image.image_to_rgb(m, self.limits.max_pixels), "image")

    def _on_compressed(self, msg: CompressedImage) -> None:
        self._on_frame(msg, lambda m: image.compressed_to_rgb(m, self.limits.max_pixels), "image/compressed")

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
            self._submit(frame, query.points, tracking=False, received=query.received, topic=topic)
        if active is not None:
            if self._listeners():
                self._submit(frame, active, tracking=True, received=frame.received, topic=topic)
            else:
                self.stats.count("frames_unheard")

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
            depth = image.depth_to_array(msg, self.limits.max_pixels)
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
        self._on_query(msg, lambda m: queries.from_polygon_stamped(m, self.limits.max_queries), "query_points")

    def _on_query(self, msg: Any, parse: Any, topic: str) -> None:
        self.stats.count("queries_in")
        received = time.monotonic()
        try:
            query = parse(msg)
        except ValueError as exc:
            self._warn(f"{topic} message", exc)
            return
        tolerance = float(self._live("stamp_tolerance"))
        dropped: PendingQuery | None = None
        parked = False
        with self._lock:
            if self._live("tracking"):
                self._active = query.points
            frame = self._frames.latest() if query.stamp is None else self._frames.find(query.stamp, tolerance)
            if frame is None and query.stamp is not None:
                dropped = self._pending.add(
                    PendingQuery(query.points, query.stamp, received + float(self._live("query_timeout")), received)
                )
                parked = True
        if parked and self._expiry is not None and self._expiry.is_canceled():
            self._expiry.reset()  # only if stopped: restarting a running timer would postpone its check
        if dropped is not None:  # warned only now: _warn must never run under _lock
            self._warn(
                topic,
                "too many queries waiting for their images; dropped the one for stamp "
                f"{dropped.stamp[0]}.{dropped.stamp[1]:09d}",
            )
        if parked:
            return
        if frame is None:
            self._warn(topic, "no image has been received yet")
            return
        self._submit(frame, query.points, tracking=False, received=received, topic=topic)

    def _expire_queries(self) -> None:
        """Runs (in the default group, like `_on_query`, which restarts it) while queries wait."""
        with self._lock:
            expired = self._pending.take_expired(time.monotonic())
            waiting = len(self._pending)
        if not waiting and self._expiry is not None:
            self._expiry.cancel()
        for q in expired:
            self._warn(
                "query",
                f"no image with stamp {q.stamp[0]}.{q.stamp[1]:09d} arrived within {self._live('query_timeout')} s",
            )

    def _submit(self, frame: Frame, points: np.ndarray, tracking: bool, received: float, topic: str) -> None:
        worker = self.worker
        if worker is None:
            return
        if not tracking and not self._listeners():
            self.stats.count("queries_unheard")
            self._log_throttled(
                f"{topic}: nobody subscribes to any output of {self.get_fully_qualified_name()}; the query is not "
                "answered"
            )
            return
        worker.submit(Job(frame=frame, points=points, tracking=tracking, received=received))

    # ------------------------------------------------------------------ the service

    def _on_request(
        self, request: QueryInteractions.Request, response: QueryInteractions.Response
    ) -> QueryInteractions.Response:
        """~/query: decode and check the request here, answer it on the worker, wait for that.

        Runs in its own callback group (one request at a time; the topics go on meanwhile). A bad
        request, a failed inference or a shutdown gets success false and a one-line message."""
        self.stats.count("requests_in")
        received = time.monotonic()
        worker = self.worker
        try:
            if worker is None:
                raise ValueError("the node is not configured")
            query = interaction_msgs.service_query(request, self.limits)
        except ValueError as exc:
            return self._refuse(response, str(exc))
        reply = Reply(query)
        frame = Frame(header=query.header, rgb=query.rgb, stamp=stamp_key(query.header.stamp), received=received)
        worker.submit(Job(frame=frame, points=query.points, tracking=False, received=received, request=reply))
        while not reply.done.wait(WAIT_SLICE_S):
            if not self.context.ok():
                return self._refuse(response, "the node is shutting down")
        if reply.failure is not None:
            return self._refuse(response, reply.failure)
        self.stats.count("requests_answered")
        return reply.response

    def _refuse(self, response: QueryInteractions.Response, reason: str) -> QueryInteractions.Response:
        self.stats.count("requests_refused")
        response.success = False
        response.message = " ".join(reason.split())
        self.get_logger().warning(f"~/query refused: {response.message}")
        return response

    # ------------------------------------------------------------------ inference (worker thread)

    def _process(self, job: Job) -> None:
        predictor = self.predictor
        reply: Reply | None = job.request
        if predictor is None:
            if reply is not None:
                reply.fail("the node is not configured")
            return
        listeners = None if reply is not None else self._listeners()
        if listeners is not None and not listeners:
            self.stats.count("frames_unheard" if job.tracking else "queries_unheard")
            return  # the last subscriber left while this job waited
        tolerance = float(self._live("stamp_tolerance"))
        if reply is not None:
            depth, intrinsics = reply.query.depth, reply.query.intrinsics
        else:
            with self._lock:
                depth = self._depths.find(job.frame.stamp, tolerance)
            intrinsics = self._camera_info_for(job.frame, tolerance)
        settings = LiftSettings(
            steps=int(self._live("motion.steps")),
            max_rotation_rad=float(self._live("motion.max_rotation")),
            max_translation_m=float(self._live("motion.max_translation")),
        )
        started = time.monotonic()
        try:
            if self._encoded_serial != job.frame.serial:  # a click on an encoded image reuses its embedding
                self._encoded_serial = None
                predictor.set_image(job.frame.rgb)
                self._encoded_serial = job.frame.serial
                self.stats.count("images_encoded")
            answer = answer_frame(predictor, job.frame.rgb, job.points, intrinsics, depth, settings, encode=False)
        except ValueError as exc:
            if reply is not None:
                reply.fail(str(exc))
            else:
                self._warn("query", exc)
            return
        self.stats.record_inference(time.monotonic() - started)
        model = {"device": str(predictor.device), "precision": predictor.precision}
        if reply is not None:
            response = QueryInteractions.Response(success=True, message="")
            response.interactions = interaction_msgs.interaction_array(
                answer, job.frame.header, model, time.monotonic() - job.received
            )
            response.masks = image.array_to_image(answer.labels, "mono8", job.frame.header, Image)
            reply.response = response
            reply.done.set()
        else:
            self._publish(answer, job, predictor, model, listeners)
            self.stats.count("frames_processed" if job.tracking else "queries_answered")
        self.stats.record_latency(time.monotonic() - job.received)

    def _camera_info_for(self, frame: Frame, tolerance: float) -> Intrinsics | None:
        """The camera info with the frame's stamp, else the latest one (a camera whose infos are
        not stamped like its images).

        Camera info and image come on separate topics, in either order. If the latest info is
        for another image size (a bag whose image size changes between frames), the frame's own
        may still be on its way: wait for it, up to `query_timeout`, rather than skip the frame.
        `stop_worker` ends the wait at once.
        """
        height, width = frame.rgb.shape[:2]
        deadline = time.monotonic() + float(self._live("query_timeout"))
        with self._camera_info_arrived:
            while True:
                own = self._camera_infos.find(frame.stamp, tolerance)
                latest = self._camera_infos.latest()
                left = deadline - time.monotonic()
                if (
                    own is not None
                    or latest is None
                    or intrinsics_fit(latest, width, height)
                    or left <= 0
                    or self._releasing
                ):
                    return own if own is not None else latest
                self._camera_info_arrived.wait(left)

    def _on_job_error(self, job: Job, exc: BaseException) -> None:
        if job.request is not None:
            job.request.fail(f"inference failed: {exc!r}")
        if not self.context.ok():
            return  # shutting down (Ctrl-C): the publishers are gone, nothing went wrong
        self.get_logger().error(f"inference failed on frame {job.frame.stamp}: {exc!r}\n{traceback.format_exc()}")

    def _on_job_dropped(self, job: Job) -> None:
        if job.request is not None:
            job.request.fail("the node stopped before answering")

    def _send(self, output: str, msg: Any) -> None:
        self._outputs[output].publish(msg)
        self.stats.count_published(output)

    def _publish(
        self, answer: FrameAnswer, job: Job, predictor: Predictor, model: dict[str, str], listeners: set[str]
    ) -> None:
        """Each output that has a subscriber, the small ones first; nothing else is computed."""
        header, rgb = job.frame.header, job.frame.rgb
        if "interactions" in listeners or "interactions_json" in listeners:
            latency = time.monotonic() - job.received
            if "interactions" in listeners:
                self._send("interactions", interaction_msgs.interaction_array(answer, header, model, latency))
            if "interactions_json" in listeners:
                self._send(
                    "interactions_json",
                    String(data=interactions.interactions_json(answer, header, model, latency_s=latency)),
                )
        if "markers" in listeners:
            self._send("markers", markers.answer_to_markers(answer, header, float(self._live("marker_lifetime"))))
        if "evaluation" in listeners:
            self._send("evaluation", String(data=evaluation.evaluation_json(answer, predictor.depth, header)))
        if "masks" in listeners:
            self._send("masks", image.array_to_image(answer.labels, "mono8", header, Image))
        if answer.depth.metric:
            if "depth_camera_info" in listeners:
                self._send(
                    "depth_camera_info", camera_info.intrinsics_to_camera_info(answer.intrinsics, header, CameraInfo)
                )
            if "depth" in listeners:
                self._send("depth", image.array_to_image(answer.depth.metres, "32FC1", header, Image))
        if "depth_relative" in listeners:
            prior = answer.depth if not answer.depth.metric else metric_depth(predictor.depth_at_input_resolution())
            self._send("depth_relative", image.array_to_image(prior.metres, "32FC1", header, Image))
        if "affordance" in listeners:
            self._send("affordance", image.array_to_image(answer.affordance, "32FC1", header, Image))
        drawing = "overlay" in listeners or "overlay_compressed" in listeners
        heated = heat_overlay(rgb, answer.affordance) if drawing or "affordance_color" in listeners else None
        if "affordance_color" in listeners:
            self._send("affordance_color", image.array_to_image(heated, "bgr8", header, Image))
        if drawing:
            drawn = draw_overlay(rgb, answer.results, labels=answer.labels, heated=heated)
            if "overlay_compressed" in listeners:
                quality = int(self._live("overlay_jpeg_quality"))
                self._send(
                    "overlay_compressed", image.bgr_to_compressed(drawn, "jpeg", header, CompressedImage, quality)
                )
            if "overlay" in listeners:
                self._send("overlay", image.array_to_image(drawn, "bgr8", header, Image))

    # ------------------------------------------------------------------ diagnostics

    def _report(self) -> None:
        worker, predictor = self.worker, self.predictor
        if worker is None or predictor is None:
            return
        p50, p95 = self.stats.latency_percentiles()
        i50, i95 = self.stats.inference_percentiles()
        s, c = self.stats, worker.counters
        with self._lock:
            parked = len(self._pending)
        values = {
            "frames in": s.frames_in,
            "depth images in": s.depth_in,
            "camera infos in": s.camera_info_in,
            "frames processed": s.frames_processed,
            "frames dropped": c.frames_dropped,
            "frames unheard": s.frames_unheard,
            "images encoded": s.images_encoded,
            "queries in": s.queries_in,
            "queries answered": s.queries_answered,
            "queries dropped": c.queries_dropped,
            "queries unheard": s.queries_unheard,
            "requests in": s.requests_in,
            "requests answered": s.requests_answered,
            "requests refused": s.requests_refused,
            "bad messages": s.bad_messages,
            "failed jobs": c.jobs_failed,
            "waiting": worker.pending(),
            "queries waiting for images": parked,
            "inference running": "yes" if worker.busy else "no",
            "outputs subscribed": ", ".join(sorted(self._listeners())) or "none",
            **{f"published {name}": n for name, n in sorted(s.published_counts().items())},
            "latency p50 s": "n/a" if p50 is None else f"{p50:.3f}",
            "latency p95 s": "n/a" if p95 is None else f"{p95:.3f}",
            "inference p50 s": "n/a" if i50 is None else f"{i50:.3f}",
            "inference p95 s": "n/a" if i95 is None else f"{i95:.3f}",
            "device": str(predictor.device),
            "precision": predictor.precision,
            "middleware": self.middleware,
        }
        ok = c.jobs_failed == 0
        self._outputs["diagnostics"].publish(
            diagnostics.status_array(
                self.get_clock().now().to_msg(),
                f"{self.get_fully_qualified_name()}: 3DOI inference",
                predictor.describe(),
                ok,
                "running",
                values,
            )
        )
        self.get_logger().info(", ".join(f"{k} {v}" for k, v in values.items()))


def _installed_config() -> Path | None:
    try:
        return Path(get_package_share_directory("threedoi_ros")) / "config"
    except PackageNotFoundError:
        return None


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT or SIGTERM (rclpy turns both into a context shutdown).

    Before `rclpy.init` the process's Fast DDS profile is chosen (`fastdds_profile`: the shipped
    100 ms heartbeat unless the deployment configured Fast DDS); the log says which.
    The executor runs on this thread with a second thread for the service group. On shutdown the
    worker gets SHUTDOWN_WAIT_S to finish its job; if it is still inside an inference then, the
    process ends at once with os._exit (after the node and the context are torn down), rather than
    let the interpreter finalise under a running torch computation.
    """
    middleware = fastdds_profile.choose_profile(os.environ, _installed_config(), Path.cwd())
    rclpy.init(args=args)
    node = InteractionNode()
    node.middleware = middleware
    node.get_logger().info(middleware)
    executor = MultiThreadedExecutor(num_threads=2)
    code = 0
    try:
        if node.get_parameter("autostart").value:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                print(f"interaction_node: {node.configure_error or 'configuration failed'}", file=sys.stderr)
                code = 1
                return code
            node.trigger_activate()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except rclpy_implementation.RCLError:
        # rclpy's signal handler shuts the context down from another thread, so the executor can be
        # building a wait set at that moment (ros2/rclpy#402, ros2/ros2cli#854): a signal, not a fault.
        if node.context.ok():
            raise
    finally:
        rclpy.try_shutdown()  # wakes a service call waiting for its answer
        ended = node.stop_worker(timeout=SHUTDOWN_WAIT_S)
        executor.shutdown(timeout_sec=SHUTDOWN_WAIT_S)
        node.destroy_node()
        if not ended:
            node.get_logger().info("exiting without waiting for the inference in progress")
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
