rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data: null
  duration:
    nanoseconds: 8300000000
  files:
  - duration:
      nanoseconds: 8300000000
    message_count: 1948
    path: run.db3
    starting_time:
      nanoseconds_since_epoch: 1796896800000000000
  message_count: 1948
  relative_file_paths:
  - run.db3
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1796896800000000000
  storage_identifier: sqlite3
  topics_with_message_count:
  - message_count: 997
    topic_metadata:
      name: /vrpn_client_node/base/pose
      offered_qos_profiles: ''
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  - message_count: 951
    topic_metadata:
      name: /vrpn_client_node/tip_ring/pose
      offered_qos_profiles: ''
      serialization_format: cdr
      type: geometry_msgs/msg/PoseStamped
      type_description_hash: 
        RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8
  version: 8
