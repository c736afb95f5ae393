"""Design spaces, Latin hypercube sampling, parallel solver runs and the resumable dataset store."""
