# The answers for one image: one Interaction per query, in query order.

# intrinsics from the CameraInfo (rescaled to the image if needed)
string CAMERA_SOURCE_CAMERA_INFO=camera_info
# no camera info: the authors' default field of view
string CAMERA_SOURCE_DEFAULT=default
# metric: the model's depth fitted to a registered depth image
string DEPTH_SOURCE_DEPTH_IMAGE=depth_image
# not metric: the authors' depth prior, metres only plausible
string DEPTH_SOURCE_PRIOR=prior

# The header of the image answered (stamp and optical frame of every 3D value).
std_msgs/Header header
uint32 width
uint32 height

# The pinhole intrinsics used to lift the answers (pixels) and where they came from.
string camera_source
float64 fx
float64 fy
float64 cx
float64 cy

# The depth the answers were lifted with: depth_metric true only for DEPTH_SOURCE_DEPTH_IMAGE.
# metres = scale * model depth + shift_m; residual_m is the fit's RMS error against the sensor
# over its valid_pixels (both 0 for the prior); depth_note says why a given depth image was not used.
bool depth_metric
string depth_source
float32 depth_scale
float32 depth_shift_m
float32 depth_residual_m
uint32 depth_valid_pixels
string depth_note

# The model that answered: device (cpu, cuda:0) and precision (fp32, bf16, fp16).
string device
string precision
# Seconds from the arrival of what triggered the answer (query or frame) to its publication.
float32 latency_s

Interaction[] interactions
