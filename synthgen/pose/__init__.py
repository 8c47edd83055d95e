"""Pose estimation maths the trainers use: error metrics, PnP, keypoint voting, the BOP19 score.
"""
