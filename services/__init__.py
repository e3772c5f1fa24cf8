"""FSD sensor-fusion services: one sub-package per service, plus shared runtime and common code."""
