schema_version: 1
robot:
  segments:
  - {name: seg1, length_m: 0.11, delta_radius_m: 0.021, extensible: true}
cameras:
- name: tip
  segment: seg1
  arc_length_m: 0.11
  mount:
    translation_m: [0.0, 0.0, 0.0]
    rotation_wxyz: [1.0, 0.0, 0.0, 0.0]
  video: tip.mp4
  timestamps: tip_pts.txt
  intrinsics: intrinsics.yaml
  calibration: {first_frame: 0, last_frame: 59, baseline_m: 0.05}
groundtruth:
  file: take.csv
  base:
    rigid_body: base
    body_to_base:
      translation_m: [-0.000701471, 0.012095075, -0.00225787]
      rotation_wxyz: [0.9541275080501492, -0.1251440420065776, -0.27070331701422823,
        0.02644581800139]
  bodies:
  - camera: tip
    rigid_body: tip_ring
    body_to_camera:
      translation_m: [0.004316877, 0.010503314, 0.015107807]
      rotation_wxyz: [0.948247184709452, 0.26651110991833954, -0.1718961089473301,
        0.015837698995147243]
sync: {offset_s: auto}
tags: {trajectory: traj2, run: 1, length: 0.11, start_pose: 0, study: demo, scene: cage,
  deformation: rod-sag, d: '0.021', theta_max: 0.327381, simulated: 'yes'}
