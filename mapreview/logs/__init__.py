"""mapreview.logs"""
