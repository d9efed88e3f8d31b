"""The Occ3D-nuScenes format: nuScenes cameras with Occ3D labels and camera masks through BEVDet info files
(``data=occ3d_nuscenes``)."""
