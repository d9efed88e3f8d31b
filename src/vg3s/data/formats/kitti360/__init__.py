"""The SSCBench-KITTI-360 format: the front-left camera with SSCBench voxel labels (``data=kitti360_sscbench``)."""
