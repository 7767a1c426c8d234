# Parameters of threedoi_ros' interaction_node, with their defaults.
#   ros2 run threedoi_ros interaction_node --ros-args --params-file config/interaction_node.yaml
# Topic names are relative to the node; remap them to your camera, e.g.
#   -r image:=/camera/color/image_raw -r camera_info:=/camera/color/camera_info
#   -r depth:=/camera/aligned_depth_to_color/image_raw -r query_point:=/camera/color/image_raw_mouse_left
/**/interaction_node:  # this node in any namespace
  ros__parameters:
    # Model. `threedoi fetch-weights` downloads the authors' checkpoint to this path.
    # 'synthetic:tiny' / 'synthetic:vit_b' name synthetic test weights (meaningless answers).
    checkpoint: "~/.cache/threedoi_ros/checkpoint_20230515.pth"
    device: cpu              # cpu, cuda, auto
    precision: auto          # auto (bf16 where native and faster, bf16/fp16 on CUDA, else fp32), fp32 (exact), bf16, fp16
    threads: 0               # CPU inference threads; 0 = one per physical core
    autostart: true          # false: wait for lifecycle transitions (configure, activate)

    # Inputs.
    image_transport: raw     # raw: `image`; compressed: `image/compressed` (jpeg/png)
    image_reliability: best_effort   # best_effort (sensor data) or reliable; see docs/node.md "QoS choices"
    image_depth: 5           # history depth of image, camera_info, depth
    query_depth: 10          # history depth of the (reliable) query subscriptions
    output_depth: 5          # history depth of the outputs
    output_reliability: reliable     # reliable (matches every subscriber) or best_effort (never resends)
    tracking: false          # true: answer the last query set on every new frame
    stamp_tolerance: 0.0     # s; stamped queries, depth images and camera infos match an image this close (0: exact)
    query_timeout: 2.0       # s a stamped query waits for its image (a frame for its own camera info)
    frame_cache: 30          # recent frames kept for stamped queries
    pending_queries: 16      # queries waiting for inference before the oldest is dropped
    max_queries: 32          # query points one message or request may ask (1..255); more: refused
    max_image_pixels: 16777216  # width x height above which an image is refused before decoding (4096x4096)

    # Outputs (all under the node's namespace, ~/...). A switched-on output is still computed and
    # published only while it has a subscriber; nobody subscribed to any: no frame is even encoded.
    # The service ~/query (threedoi_msgs/srv/QueryInteractions) is always offered while active.
    publish:
      masks: true            # ~/masks, mono8 label image
      affordance: true       # ~/affordance, 32FC1
      affordance_color: true # ~/affordance/color, bgr8
      depth: true            # ~/depth/image, 32FC1 metres, only when fitted to a depth image; with ~/depth/camera_info
      depth_relative: true   # ~/depth/relative, 32FC1 from the depth prior (not metric), every answer
      overlay: true          # ~/overlay, bgr8 for rqt_image_view
      overlay_compressed: true  # ~/overlay/compressed, JPEG, for viewing over Wi-Fi
      markers: true          # ~/markers, MarkerArray for RViz
      interactions: true     # ~/interactions, threedoi_msgs/InteractionArray
      interactions_json: true   # ~/interactions/json, JSON (schema threedoi_ros/interactions v1)
      evaluation: false      # ~/evaluation, per-query model-frame data for offline scoring
    overlay_jpeg_quality: 80 # JPEG quality of ~/overlay/compressed (1..100)
    motion:
      steps: 10              # poses per motion proposal
      max_rotation: 1.8      # rad a rotating part opens
      max_translation: 0.4   # m a sliding part opens
    marker_lifetime: 5.0     # s before RViz drops markers (0: forever)
    diagnostics_period: 5.0  # s between /diagnostics messages and status log lines
