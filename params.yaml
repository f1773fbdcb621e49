# Parameters of each stage (dvc.yaml names the groups). Defaults are in the code; what is
# written here overrides them. `dvc exp run -S estimate.lambda_R=0.6` tries a variation.
ingest:
  max_gap_s: 0.1          # mocap gaps longer than this make the frames inside them invalid
estimate:
  backend: orbslam3       # orbslam3 | colmap | replay
  lambda_R: auto          # rotation weight of the projection cost: auto = sqrt(segment length / 1 m); a number (the paper: 0.4) for every segment
  scale: auto             # auto | calibration | kinematics
  bridge_lost: true       # frames SLAM lost: camera rotation from frame-to-frame odometry, fitted on rotation
  bridge_pair_model: essential  # each frame pair's rotation: essential (from its essential matrix) | rotation (rotation-only fit)
  bridge_kinematic: true  # refit each bridged frame pair's rotation on the translation direction the PCC fit gives it
  bridge_fuse: true       # bridged frames weighed against every SLAM anchor through the odometry (a rotation pose graph)
  reject_jumps: true      # a SLAM pose that jumps while tracking and stays off: the frames from the jump on are bridged
  fit_jump_steps: 20      # a jump is also a shift of the SLAM positions off the PCC fit by this many of its usual frame-to-frame changes (0: off)
  use_map_video: true     # orbslam3: feed a camera's map_video (trial.yaml) before the trial
evaluate:
  rpe_delta_frames: 1     # RPE step
  snapshots: 4            # instants of the 3-D shape figure
report:
  title: softpipe shape-sensing report
  pdf: true
  group_by: [trajectory, length, scene, backend]
