# A demand shock: requests from these zones arrive `multiplier` times as often during
# start_s .. start_s + length_s (seconds after the start of the scored window).
uint16[<=263] zones
uint32 start_s
uint32 length_s
float64 multiplier
