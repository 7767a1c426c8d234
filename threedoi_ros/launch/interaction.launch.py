"""Start threedoi_ros' interaction node:

    ros2 launch threedoi_ros interaction.launch.py namespace:=robot image:=/camera/color/image_raw \
        camera_info:=/camera/color/camera_info depth:=/camera/aligned_depth_to_color/image_raw \
        query_point:=/camera/color/image_raw_mouse_left image_transport:=compressed

Arguments: the node's namespace, its parameters file (default: the installed
config/interaction_node.yaml), each input topic (remapped onto the node's relative input names;
with image_transport compressed the node reads `<image>/compressed`) and the image transport. The
outputs are `<namespace>/interaction_node/...` and the service `<namespace>/interaction_node/query`.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

# The node's input topics (nodes/parameters.py INPUT_TOPICS) and the default each is remapped to.
INPUTS = {
    "image": "image",
    "camera_info": "camera_info",
    "depth": "depth",
    "query_point": "query_point",
    "query_point_stamped": "query_point_stamped",
    "query_points": "query_points",
}


def generate_launch_description() -> LaunchDescription:
    arguments = [
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node"),
        DeclareLaunchArgument(
            "params_file",
            default_value=PathJoinSubstitution([FindPackageShare("threedoi_ros"), "config", "interaction_node.yaml"]),
            description="parameters file of the node (its key /**/interaction_node matches it in any namespace)",
        ),
        DeclareLaunchArgument(
            "image_transport",
            default_value="raw",
            choices=["raw", "compressed"],
            description="raw: subscribe to the image topic; compressed: to <image>/compressed",
        ),
        DeclareLaunchArgument(
            "image", default_value=INPUTS["image"], description="colour image topic (sensor_msgs/Image)"
        ),
        DeclareLaunchArgument(
            "camera_info", default_value=INPUTS["camera_info"], description="camera info of the colour image"
        ),
        DeclareLaunchArgument(
            "depth",
            default_value=INPUTS["depth"],
            description="depth image registered to the colour image (16UC1 mm or 32FC1 m)",
        ),
        DeclareLaunchArgument(
            "query_point",
            default_value=INPUTS["query_point"],
            description="geometry_msgs/Point clicks on the latest image (rqt_image_view: <image>_mouse_left)",
        ),
        DeclareLaunchArgument(
            "query_point_stamped",
            default_value=INPUTS["query_point_stamped"],
            description="geometry_msgs/PointStamped queries",
        ),
        DeclareLaunchArgument(
            "query_points", default_value=INPUTS["query_points"], description="geometry_msgs/PolygonStamped queries"
        ),
    ]
    remappings = [(name, LaunchConfiguration(name)) for name in INPUTS]
    remappings.append(("image/compressed", [LaunchConfiguration("image"), "/compressed"]))
    node = Node(
        package="threedoi_ros",
        executable="interaction_node",
        name="interaction_node",
        namespace=LaunchConfiguration("namespace"),
        parameters=[LaunchConfiguration("params_file"), {"image_transport": LaunchConfiguration("image_transport")}],
        remappings=remappings,
        output="screen",
        emulate_tty=True,
    )
    return LaunchDescription([*arguments, node])
