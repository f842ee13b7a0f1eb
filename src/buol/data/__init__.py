"""Readers of the 3D-Front / Matterport3D files, training targets, the synthetic benchmark."""
