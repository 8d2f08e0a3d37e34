# Sourced by the Makefile and CI: point wgpu at Mesa's software Vulkan driver (lavapipe).
icd=$(ls /usr/share/vulkan/icd.d/lvp_icd*.json 2>/dev/null | head -n 1)
if [ -n "$icd" ]; then export VK_DRIVER_FILES="$icd"; export VK_ICD_FILENAMES="$icd"; fi
export WGPU_BACKEND=vulkan
export NODEVICE_SELECT=1
