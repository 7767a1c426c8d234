# What 3DOI says about one query pixel, in 2D (the colour image's pixels: x right, y down) and
# lifted into 3D (metres in the optical frame of InteractionArray.header: x right, y down,
# z forward). A `has_*` flag that is false means the field beside it is all zeros and meaningless;
# `note` says why (empty when everything the articulation calls for was computed).

# the affordance heatmap's peak on the part
string GRASP_SOURCE_AFFORDANCE=affordance
# the heatmap was flat: the mask's centroid
string GRASP_SOURCE_MASK_CENTROID=mask_centroid
# path_amounts in radians about the axis
string MOTION_ROTATION=rotation
# path_amounts in metres along sliding_direction
string MOTION_TRANSLATION=translation

# Position of the query in the request (0-based); its mask is label index + 1 in the masks image.
uint32 index
# The query pixel as given (z = 0).
geometry_msgs/Point point
# The pixel of the 1024x768 model frame the network was prompted with (x, y).
int32[2] model_point

# The four heads (classes: movable one_hand/two_hands/fixture, rigid no/yes,
# articulation freeform/rotation/translation, action free/pull/push).
Classification movable
Classification rigid
Classification articulation
Classification action

# The mask's bounding box, x_min, y_min, x_max, y_max in pixels.
float32[4] box
# The model-frame mask's box divided by (1024, 768, 1024, 768).
float32[4] box_normalized
# The rotation axis in the image, x1, y1, x2, y2 in pixels from border to border; has_axis is
# true when articulation.label is rotation (axis_2d is meaningless otherwise).
bool has_axis
float32[4] axis_2d
# The axis head's raw output (sin 2t, cos 2t, r), whatever the articulation.
float32[3] axis_params
# The affordance heatmap's most likely cell centre (pixels, z = 0) and its probability.
geometry_msgs/Point affordance_peak
float32 affordance_max
# Pixels of the mask at the image's resolution.
uint32 mask_area

# 3D. The grasp: the pixel chosen (z = 0; grasp_source empty when none was) and, when has_grasp,
# the point on the part in metres.
string grasp_source
geometry_msgs/Point grasp_pixel
bool has_grasp
geometry_msgs/Point grasp_point
# The part's plane normal (unit, out of the surface towards the camera).
bool has_surface_normal
geometry_msgs/Vector3 surface_normal
# Rotation: a point on the axis (metres) and its unit direction.
bool has_rotation_axis
geometry_msgs/Point axis_point
geometry_msgs/Vector3 axis_direction
# Translation: the unit direction the part slides along.
bool has_sliding_direction
geometry_msgs/Vector3 sliding_direction
# The proposed opening motion (empty when there is none): its kind (MOTION_*), the grasp point at
# each pose (metres, from the closed pose), the amount of each pose and its unit (rad or m).
string motion_type
geometry_msgs/Point[] grasp_path
float32[] path_amounts
string path_unit

# Why something is missing (no valid depth on the part, a surface seen edge-on, ...).
string note
