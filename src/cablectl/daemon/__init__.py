"""The cablectl daemon: board link, control loops, socket API and service glue."""
