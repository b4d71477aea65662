"""The whole χ0 recipe as one resumable job (`chi0 demo`)."""
