"""Evaluation: the paper's depth, pose and heterogeneity tables (docs/EVAL.md has each protocol and its source).

metrics.py          depth error metrics and the protocol crops (pure numpy)
trajectory_error.py associations (TUM's, evo's), Umeyama alignment, APE, RPE with evo's options, snippet ATE
kitti_segments.py   the KITTI odometry benchmark's segment errors (devkit evaluate_odometry.cpp) and its plots
splits.py           what each split is: its protocol, its frames in DATA, its ground truth
resample.py         where a prediction lands on a ground-truth grid (the store's crop and resize undone)
predict.py          the trained network on stored frames: disparities and triplet poses
depth.py, pose.py   `eval depth`, `eval pose` and `eval trajectory`
table.py            `eval table` (the heterogeneity table)
report.py           metrics.json, per_frame.csv, PNG panels, printed tables
cli.py              the `simvodis-data eval` sub-commands
"""
