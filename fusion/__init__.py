"""lumenpose estimation: snapshot solvers, measurement models, filters, smoothers (no zenoh)."""
