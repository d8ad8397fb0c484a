#!/usr/bin/env bash
# Installs the system packages h2r needs on a Debian machine, once: a software Vulkan driver
# (lavapipe, Debian's mesa-vulkan-drivers) beside the base image's llvmpipe GL, and h5py for the
# system Python (python3-h5py: the test that libhdf5 reads our HDF5 export). Idempotent and quiet.
set -euo pipefail
need=()
[ -e /usr/share/vulkan/icd.d/lvp_icd.x86_64.json ] || ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || need+=(mesa-vulkan-drivers)
ldconfig -p 2>/dev/null | grep 'libvulkan.so.1' >/dev/null || need+=(libvulkan1)
ldconfig -p 2>/dev/null | grep 'libEGL.so.1' >/dev/null || need+=(libegl1 libegl-mesa0 libgl1-mesa-dri)
/usr/bin/python3 -c 'import h5py' >/dev/null 2>&1 || need+=(python3-h5py)
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "installing system packages: ${need[*]}" >&2
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "warning: missing ${need[*]}; install them (apt-get install ${need[*]}) for the software renderer" >&2
  fi
fi
# Mesa's loaders complain when this is unset; point it at a private folder.
if [ -z "${XDG_RUNTIME_DIR:-}" ]; then
  mkdir -p "/tmp/h2r-xdg-$(id -u)" && chmod 700 "/tmp/h2r-xdg-$(id -u)"
fi
