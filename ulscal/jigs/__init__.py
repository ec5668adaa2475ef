"""Jig models: the calibration rig, the test jig and application scenes (data in jig_models/)."""
