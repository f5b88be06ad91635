# On update, rebuild the reconstruction from every bundle at its current poses (upper bound; slow on purpose).
name: from_scratch
