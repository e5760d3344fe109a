"""Datasets: DROID (raw, RLDS), LeRobot v3 (read and write) and RoboArena as one ``Episode`` record,
clip sampling on the control clock, and the ``ClipDataset`` the trainer uses (docs/data.md).

Modules: ``config`` (no torch), ``episode``, ``readers`` (``read_episode``, ``read_states``, ``list_episodes``), ``index``,
``clips`` (``ClipDataset``, torch), ``lerobot`` (``LeRobotWriter``, no torch), ``video``, ``testing``.
"""
