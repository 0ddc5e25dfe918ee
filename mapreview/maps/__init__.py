"""mapreview.maps"""
