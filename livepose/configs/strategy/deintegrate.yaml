# On update, de-integrate the bundle at its stale poses and re-integrate it at the new ones (the paper).
# Needs a method with a de-integrator (method=rgbd: exact; learned methods: approximate).
name: deintegrate
