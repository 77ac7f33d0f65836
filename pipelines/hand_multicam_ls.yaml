# The paper's least-squares baseline (Wu & Huang 1999 compare their method against it):
# DLT triangulation over all views, least-squares palm pose, gradient-based IK, alternated per frame.
name: hand_multicam_ls
description: least-squares baseline (DLT, LS pose, gradient IK)
seed: 0
stages:
  - stage: sync            # group per-camera messages into multi-view frames by capture time
    method: time
    params: {tolerance_ms: null}          # null: half the frame period
  - stage: keypoints2d     # the 2D keypoints recorded in the session
    method: recorded
    params: {min_score: 0.0}
  - stage: undistort
    method: newton
  - stage: triangulate
    method: dlt
    params: {min_views: 2}
  - stage: hand_model      # subject bone lengths: medians of triangulated segment lengths over the session
    method: median
    params: {side: right, min_samples: 10, couple_dip: true}
  - stage: pose            # G(theta)
    method: ls
  - stage: ik              # L(R, T)
    method: lm
    params: {max_nfev: 100, fingertips_only: false}
  - stage: solve           # alternate G and L per frame until e stops decreasing; plain least-squares e
    method: alternate
    params: {max_iterations: 15, tolerance_mm: 0.2, robust_radius_mm: null, prior_weight: 1.0e-4,
             min_palm_points: 3, restart_after_unsolved: true}
  - stage: export
    method: csv
    params: {filename: hand.csv}
