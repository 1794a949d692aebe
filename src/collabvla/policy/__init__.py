"""The runtime: the reflect-ask/act loop (CollabPolicy), action smoothing and humans."""
