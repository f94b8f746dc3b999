"""Shared test set-up: under pytest-xdist (the default, ``-n auto``) each worker computes on one
torch thread, so the workers together use the cores once instead of fighting over them."""

import os

import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
