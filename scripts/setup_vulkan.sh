#!/usr/bin/env bash
# Placeholder until the Collab-Sim issue lands: the simulator's CPU Vulkan driver (Mesa lavapipe) setup.
echo "setup_vulkan: simulator rendering setup not yet built"
