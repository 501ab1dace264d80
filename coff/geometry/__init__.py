"""Poses, frame conventions, 7-DoF boxes, the BEV grid, rotated IoU and NMS (see docs/conventions.md)."""
from coff.geometry.boxes import (
    bev_corners, box_corners, check_boxes, opv2v_to_world_box, points_in_boxes, transform_boxes,
    world_box_to_opv2v, world_to_sensor_boxes,
)
from coff.geometry.conventions import BOX_DIM, BOX_FIELDS, NEAR_FAR_SPLIT_M, POINT_FIELDS, POSE_FIELDS_OPV2V, wrap_angle
from coff.geometry.grid import BEVGrid
from coff.geometry.iou import (
    bev_corners_torch, bev_intersection_area, bev_intersection_area_torch, bev_iou, bev_iou_paired,
    bev_iou_paired_torch, bev_iou_torch, iou_3d, iou_3d_paired, iou_3d_paired_torch, iou_3d_torch,
)
from coff.geometry.nms import rotated_nms, rotated_nms_torch
from coff.geometry.transforms import (
    as_pose_matrix, invert, matrix_to_pose, pose_to_matrix, sender_to_receiver, transform_points, yaw_of,
)

__all__ = [
    "BOX_DIM", "BOX_FIELDS", "NEAR_FAR_SPLIT_M", "POINT_FIELDS", "POSE_FIELDS_OPV2V", "wrap_angle",
    "BEVGrid",
    "bev_corners", "box_corners", "check_boxes", "opv2v_to_world_box", "points_in_boxes", "transform_boxes",
    "world_box_to_opv2v", "world_to_sensor_boxes",
    "bev_corners_torch", "bev_intersection_area", "bev_intersection_area_torch", "bev_iou", "bev_iou_torch",
    "iou_3d", "iou_3d_torch", "bev_iou_paired", "bev_iou_paired_torch", "iou_3d_paired", "iou_3d_paired_torch",
    "rotated_nms", "rotated_nms_torch",
    "as_pose_matrix", "invert", "matrix_to_pose", "pose_to_matrix", "sender_to_receiver", "transform_points",
    "yaw_of",
]
