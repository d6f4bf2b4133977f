"""Downstream applications of calibrated panoramic depth (paper Section 4).

* :mod:`jpanocal.apps.localization`: map-free visual localization from one reference
  panorama (Section 4.2).
* :mod:`jpanocal.apps.navigation`: occupancy mapping, pose tracking, exploration and
  point-goal navigation (Section 4.1).
"""
