"""mmn: a tutorial and reproduction kit for 2D3D-MatchNet (Feng, Hu, Ang, Lee, ICRA 2019).

One module per topic, in layers. A module imports only from the layers below its own and, within
its layer, only from the modules listed before it (``tests/test_layering.py`` keeps this true;
``python -m mmn.layering`` prints every module with its lines and imports):

============  ======================================================================================
layer         modules
============  ======================================================================================
foundations   errors, utils, pools, configs, geometry, classes, pointcloud
data          robotcar, scene, world, world_comparison, sources, inputs, lidar_map
mining        keypoints, mining, dataset
model         precision, network, checkpoint, synthetic_triplets
cores         retrieval, pose_voting, localize
drivers       train, evaluation, calibration, data_scaling, failures, exercises
top           demo, cli
============  ======================================================================================

What each holds, and its notebook:

* ``errors`` the kit's exception types; ``utils`` atomic writes, progress bars, seeds, the data
  root; ``pools`` where independent work units run (this process, local processes, a Dask cluster); ``configs`` the one registry of named configurations and their base class; ``geometry``
  SE3, rotations, projection; ``classes`` the semantic classes; ``pointcloud`` point-cloud files.
* ``robotcar`` the Oxford RobotCar readers and writers (01); ``scene`` the procedural city (01);
  ``world`` the simulated RobotCar rig driving it (01); ``world_comparison`` do two worlds agree
  within tolerances; ``sources`` a run source: a world or Oxford RobotCar run folders (the
  latter without ground truth); ``inputs`` the command-line convention for inputs, a world from a folder or
  a preset, the thread budget; ``lidar_map`` push-broom scans + INS -> 60 m submaps, ground
  removed (01).
* ``keypoints`` ISS and SIFT (02); ``mining`` 2D-3D correspondence mining (03); ``dataset`` the
  patch dataset (03).
* ``precision`` fp32 or bf16 autocast, chosen by the hardware; ``network`` the VGG + PointNet
  triplet network and its loss (04); ``checkpoint`` the checkpoint format, the shipped default;
  ``synthetic_triplets`` learnable triplet data with a known answer (tests, benchmarks).
* ``retrieval`` descriptors and top-K recall (05); ``pose_voting`` gravity-aware pose voting (06);
  ``localize`` PnP + RANSAC, the protocols, pose errors, the SIFT-map baseline (06).
* ``train`` training (04); ``evaluation`` the evaluation loop, results and the D study (05, 06);
  ``calibration`` the vote estimator's match likelihoods, the checkpoint's and the SIFT map's
  (06); ``data_scaling`` the data-scaling study of the descriptor (04); ``failures`` failure
  analysis (07); ``exercises`` the notebooks' exercises.
* ``demo`` the whole pipeline on one world; ``cli`` ``python -m mmn <stage>``.

Subpackages (``scene``, ``world``, ``dataset``, ``localize``, ``failures``) are one entry of the
table; their parts import each other without a cycle, and their ``__init__`` re-exports what other
code uses.
"""

__version__ = "0.1.0"

from .errors import MMNError  # noqa: F401  (re-exported: ``except mmn.MMNError``)
