"""mapreview.sim"""
