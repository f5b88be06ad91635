# The ground-truth poses, each issued at its own frame; no updates ever.
name: static
