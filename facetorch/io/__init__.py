"""Files in and out: audio at any rate and width, video containers, corpus folders, landmark layouts."""
