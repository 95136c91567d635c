"""What a job leaves besides its model: the MCAP recording and the learning-curve figure."""
