"""Reading and writing ROS bags (rosbags), and the message conversions phenocli needs."""
