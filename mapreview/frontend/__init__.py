"""mapreview.frontend"""
