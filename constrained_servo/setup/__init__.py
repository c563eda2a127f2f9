"""Setup tools: what makes a robot file and a rig ready, before any servoing loop runs.

* :mod:`.new_robot`: a starter robot file for any URDF arm (tag plate, cameras, start, goal).
* :mod:`.setup_check`: renders the start and goal views and checks every tag is seen.
* :mod:`.calibration`: the simulated calibration driver and the rig file it writes.
* :mod:`.calibration_images`: calibration from a folder of real stereo images (intrinsics
  estimated, or kept fixed from files).
* :mod:`.rig_files`: intrinsics in (ROS ``camera_info``, OpenCV ``FileStorage``), the rig out
  (``camera_info`` per camera, a URDF snippet, ``static_transform_publisher`` arguments).
* :mod:`.printing`: the tag plate and calibration boards as true-size PDFs.

These use the robot, the world and the vision layers and are used by the loops (a world run
reads a calibrated rig) and the command line; they drive no controller.
"""
