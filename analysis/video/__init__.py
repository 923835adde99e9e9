"""``poet render``: agents walking their courses, as frames, then as a GIF or an MP4.

``render`` draws the frames with no display; ``encode`` writes them to a file.
"""
