"""The depth methods, one module per registered method: ``md2`` (also the day prior and HE +
Monodepth2), ``rnw``, ``steps``, ``sie_md2``, and the diagnostic bounds ``md2_gt_depth`` and
``md2_gt_pose``."""
