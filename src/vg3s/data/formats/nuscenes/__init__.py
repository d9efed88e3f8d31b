"""The nuScenes format: nuScenes cameras with SurroundOcc labels through GaussianFormer info files (``data=nuscenes``,
``data=synthetic``)."""
