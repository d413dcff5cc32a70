"""Training codecs around a frozen task network: options, the frozen context, one point, restarts, sweeps."""
