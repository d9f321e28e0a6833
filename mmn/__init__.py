"""mmn: a tutorial and reproduction kit for 2D3D-MatchNet (Feng, Hu, Ang, Lee, ICRA 2019).

One flat module per pipeline stage (each runnable as ``python -m mmn <stage>``):

=================  ==========================================================  ==========
module             stage                                                       notebook
=================  ==========================================================  ==========
``robotcar``       Oxford RobotCar readers and writers (INS, scans, images)    01
``scene``          the procedural city: geometry, semantic classes, textures   01
``world``          the simulated RobotCar rig driving the city                 01
``lidar_map``      push-broom scans + INS -> 60 m submaps, ground removed     01
``keypoints``      ISS (3D) and SIFT (2D) keypoints                            02
``mining``         2D-3D correspondence mining                                 03
``dataset``        the 2D-3D patch dataset (shards, torch Datasets)            03
``network``        VGG + PointNet triplet network and its loss                 04
``train``          training (single process or torchrun DDP)                   04
``retrieval``      descriptors and top-K recall                                05
``localize``       PnP + RANSAC localisation, protocols, baselines             06
``analysis``       failure-case analysis                                       07
``demo``           the whole pipeline on one world                             all
=================  ==========================================================  ==========

Shared pieces: ``errors`` (the kit's exception types), ``geometry`` (SE3, rotations),
``confs`` (named configurations), ``utils`` (atomic writes, progress bars, seeding), ``viz``.
"""

__version__ = "0.1.0"

from .errors import MMNError  # noqa: F401  (re-exported: ``except mmn.MMNError``)
