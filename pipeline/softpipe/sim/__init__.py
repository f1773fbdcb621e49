"""The simulator: synthetic trials with known truth (docs/simulation.md).

``camera`` (pinhole + OpenCV distortion), ``scenes`` (textured quads: room, checkerboard cage),
``render`` (homography renderer with realism effects), ``motion`` (Table I trajectories,
calibration move, start poses), ``deform`` (variable-curvature rod with gravity sag) and
``presets`` (the studies); ``softpipe.stages.simulate`` writes the trial folders.
"""
