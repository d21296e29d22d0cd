"""Campaigns (`hil campaign`): the offline closed loop over many drawn plants, on Dask, into one results table."""
