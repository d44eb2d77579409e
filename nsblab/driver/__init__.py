"""The Khepera II link: protocol codec, serial transport and the robot client."""
