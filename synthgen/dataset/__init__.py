"""BOP datasets on disk: file I/O, the shard layout and sidecar labels, gt_info semantics, checks,
and exports (webdataset, COCO) and inspection.
"""
