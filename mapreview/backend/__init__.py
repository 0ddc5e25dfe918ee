"""mapreview.backend"""
