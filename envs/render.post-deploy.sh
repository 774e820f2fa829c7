#!/bin/sh
# Snakemake runs this in the env after creating it: pyrender without its pins (PyOpenGL
# 3.1.0, networkx 2.2 break on Python 3.11); its real needs are in the env file.
set -e
python -m pip install --no-deps pyrender==0.1.45
