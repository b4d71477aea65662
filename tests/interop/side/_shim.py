"""Imported first by every side-venv script: offline hub and the torchvision shim LeRobot needs beside CPU torch."""

import os
import sys
import types

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.modules.setdefault("torchvision._meta_registrations", types.ModuleType("torchvision._meta_registrations"))
