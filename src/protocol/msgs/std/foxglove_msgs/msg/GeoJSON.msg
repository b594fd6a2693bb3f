# foxglove_msgs/msg/GeoJSON
# GeoJSON data for annotating maps

# GeoJSON data encoded as a UTF-8 string
string geojson
