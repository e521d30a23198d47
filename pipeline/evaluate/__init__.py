"""Evaluation: the paper's depth, pose and heterogeneity tables (docs/EVAL.md has each protocol and its source).

metrics.py          depth error metrics and the protocol crops (pure numpy)
trajectory_error.py associations (TUM's, evo's), Umeyama alignment, APE, RPE with evo's options, snippet ATE,
                    and the errors of one paired trajectory as both pose commands report them
kitti_segments.py   the KITTI odometry benchmark's segment errors (devkit evaluate_odometry.cpp) and its plots
splits.py           what each split is (depth and pose): its protocol, its frames in DATA, its ground truth
resample.py         where a prediction lands on a ground-truth grid (the store's crop and resize undone)
predict.py          the trained network on stored frames: disparities and triplet poses
depth.py            `eval depth`
pose.py             `eval pose` (a store's sequences)
trajectory_files.py `eval trajectory` (two trajectory files)
table.py            `eval table` (the heterogeneity table)
report.py           metrics.json, per_frame.csv, PNG panels, printed tables
(the `simvodis-data eval` sub-commands are pipeline/cli/evaluate.py)
"""
