"""What an episode produced and how it is stored: the episode record, the per-job
episode log (``episodes.hdf5``) and the datasets merged from many jobs' logs.

The worker writes the logs and the server reads them (to merge a data-collection
campaign's episodes into one dataset); both import this package, which imports nothing of
the project but ``policy_interface``.
"""
