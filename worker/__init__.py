"""Robot-side code: backends, the control loop, job runner, self-test, HDF5 logs."""
